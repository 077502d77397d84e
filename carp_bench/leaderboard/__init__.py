"""The leaderboard harness: a fixed protocol, safe submissions, scoring, published boards.

Layout (each module one job; pure statistics apart from I/O and plotting):

* :mod:`~carp_bench.leaderboard.protocol` - the protocol of a scenario as versioned data
  (``protocols/*.json``): hold lengths, episodes, seeds, stratified traits, batching,
  time budget, bootstrap;
* :mod:`carp_bench.scoring.stats` (beside the rest of scoring) - IQM, stratified
  bootstrap CI, the aggregates of SPEC section 8, as pure functions over arrays;
* :mod:`~carp_bench.leaderboard.submission` - submission directories and their manifest;
  ONNX, safetensors MLP, Python entry point (``trust_code`` only), built-in policies;
  pickles refused; the safetensors and ONNX MLP are :mod:`carp_bench.mlp` (the shipped
  baselines' format too) and :mod:`~carp_bench.leaderboard.export` makes a submission of
  an SB3 model;
* :mod:`~carp_bench.leaderboard.runner` - one batch of episodes, a failing policy failing
  its episodes (with the reason), never the run;
* :mod:`~carp_bench.leaderboard.executors` - serial, local processes, Ray;
* :mod:`~carp_bench.leaderboard.scorer` - the result file, resuming, ``verify``;
* :mod:`~carp_bench.leaderboard.board` - ``carp-bench submit`` as a function: the
  built-ins' and trained folders' manifests, where results go, skip / resume /
  incomplete, the board re-rendered (:func:`~carp_bench.leaderboard.board.submit`);
* :mod:`~carp_bench.leaderboard.render` and :mod:`~carp_bench.leaderboard.diagrams` -
  the Markdown board, the CF/CI plot, speed-time and position-time diagrams.

The commands ``carp-bench submit | leaderboard | verify | plot | export-sb3`` live in
:mod:`carp_bench.cli.leaderboard` and :mod:`carp_bench.cli.plot` (the CLI is the top
layer; nothing here imports it); they parse their arguments and call these functions.

Typical use from Python::

    from carp_bench.leaderboard import score, submit, verify, verify_many
    result = score("my-submission/", out="leaderboards/carp/Ring-v0/mine.json")
    report = submit(["my-submission/"], only_missing=True)   # as `carp-bench submit`
    print(verify("leaderboards/carp/Ring-v0/mine.json"))
    # several results, re-scored in one set of workers: a spot check of each
    for report in verify_many(["a.json", "b.json"], sample=1, episodes_per_batch=2):
        print(report)
"""

from __future__ import annotations

from carp_bench.leaderboard.protocol import Protocol, ProtocolEpisode, get_protocol, protocol_ids
from carp_bench.leaderboard.scorer import score, verify, verify_many
from carp_bench.leaderboard.board import submit
from carp_bench.scoring.stats import aggregate, iqm, stratified_bootstrap_ci
from carp_bench.leaderboard.submission import Submission, SubmissionError, load_submission

__all__ = ["Protocol", "ProtocolEpisode", "get_protocol", "protocol_ids", "score", "verify",
           "verify_many", "submit", "aggregate", "iqm", "stratified_bootstrap_ci", "Submission",
           "SubmissionError", "load_submission"]
