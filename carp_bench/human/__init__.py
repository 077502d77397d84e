"""Human drivers in the loop: the advisory speedometer, real-time trials, questionnaires
and the user-study toolkit (runner and analysis).

Modules (pygame, statsmodels and matplotlib are imported only where needed; install them
with the ``human`` extra: ``pip install ".[human]"`` in a clone, ``pip install
"carp-bench[human]"`` from an index; :func:`carp_bench.extras.install_hint` names the form
for this install):

* :mod:`~carp_bench.human.speedometer`: the paper's speedometer (green band, red line).
* :mod:`~carp_bench.human.view`: the drive window (ring, road ahead, speedometer).
* :mod:`~carp_bench.human.input`: pedals from keyboard / joystick, the scripted participant.
* :mod:`~carp_bench.human.trial`: the real-time loop over the PettingZoo env and its log.
* :mod:`~carp_bench.human.questionnaires`: NASA Raw TLX, SUS, the likelihood item.
* :mod:`~carp_bench.human.study`: study designs, counterbalancing, the resumable runner.
* :mod:`~carp_bench.human.analyze`: result tables, repeated-measures ANOVA, figures.
"""
