"""The post-trial questionnaires: NASA Raw TLX, SUS and the likelihood item.

Scoring is pure functions over an answers dict (keys below); the pygame form asks the
items one per screen in the drive window.

* **NASA-TLX** (Hart & Staveland 1988), six scales of 21 gradations, answered 0-20
  (``tlx_mental``, ``tlx_physical``, ``tlx_temporal``, ``tlx_performance``,
  ``tlx_effort``, ``tlx_frustration``; performance is anchored "perfect" (0) to
  "failure" (20), so on every scale higher is more workload). The **Raw TLX** is their
  unweighted mean, 0-20 (the paper's table reports values of 6-10 on this scale);
  ``raw_tlx_100`` is the same on 0-100.
* **SUS** (Brooke 1996), ten items 1 (strongly disagree) to 5 (strongly agree),
  ``sus_1`` .. ``sus_10``. Score ``2.5 * (sum over odd items of (x - 1) + sum over even
  items of (5 - x))``, 0-100.
* **Likelihood**: "How likely are you to use this system in the real world?", 1 (very
  unlikely) to 5 (very likely), ``likelihood``.
* ``comments``: optional free text.
"""

from __future__ import annotations

import textwrap
from dataclasses import dataclass

import numpy as np

from carp_bench.human.fonts import font

__all__ = ["Item", "TLX_ITEMS", "SUS_ITEMS", "LIKELIHOOD_ITEM", "ALL_ITEMS", "COMMENTS_KEY",
           "TLX_TO_100", "SCORE_RANGES",
           "validate_answers", "raw_tlx", "sus_score", "score_answers", "QuestionnaireForm",
           "ScriptedAnswers", "ask", "QuestionnaireAborted", "plausible_answers"]


@dataclass(frozen=True)
class Item:
    """One rating item: answered with an int in ``[low, high]``."""

    key: str
    questionnaire: str
    text: str
    low_label: str
    high_label: str
    low: int
    high: int


_TLX = [
    ("mental", "Mental demand", "How mentally demanding was the task?", "Very low", "Very high"),
    ("physical", "Physical demand", "How physically demanding was the task?", "Very low",
     "Very high"),
    ("temporal", "Temporal demand", "How hurried or rushed was the pace of the task?",
     "Very low", "Very high"),
    ("performance", "Performance", "How successful were you in accomplishing what you were "
     "asked to do?", "Perfect", "Failure"),
    ("effort", "Effort", "How hard did you have to work to accomplish your level of "
     "performance?", "Very low", "Very high"),
    ("frustration", "Frustration", "How insecure, discouraged, irritated, stressed, and "
     "annoyed were you?", "Very low", "Very high"),
]
TLX_ITEMS = tuple(Item(f"tlx_{k}", "NASA-TLX", f"{title}: {q}", lo, hi, 0, 20)
                  for k, title, q, lo, hi in _TLX)

_SUS = [
    "I think that I would like to use this system frequently.",
    "I found the system unnecessarily complex.",
    "I thought the system was easy to use.",
    "I think that I would need the support of a technical person to be able to use this system.",
    "I found the various functions in this system were well integrated.",
    "I thought there was too much inconsistency in this system.",
    "I would imagine that most people would learn to use this system very quickly.",
    "I found the system very cumbersome to use.",
    "I felt very confident using the system.",
    "I needed to learn a lot of things before I could get going with this system.",
]
SUS_ITEMS = tuple(Item(f"sus_{i + 1}", "SUS", text, "Strongly disagree", "Strongly agree", 1, 5)
                  for i, text in enumerate(_SUS))
LIKELIHOOD_ITEM = Item("likelihood", "Use", "How likely are you to use this system in the "
                       "real world?", "Very unlikely", "Very likely", 1, 5)
ALL_ITEMS = TLX_ITEMS + SUS_ITEMS + (LIKELIHOOD_ITEM,)
COMMENTS_KEY = "comments"
_BY_KEY = {item.key: item for item in ALL_ITEMS}

#: Raw TLX (0-20, the scales' range) on the 0-100 scale many studies report.
TLX_TO_100 = 5.0
#: The range of each score :func:`score_answers` adds to the items (the likelihood item
#: keeps its own): the TLX scales' (their mean), five times that, and SUS's 0-100.
SCORE_RANGES = {"tlx_raw": (TLX_ITEMS[0].low, TLX_ITEMS[0].high),
                "tlx_raw_100": (TLX_TO_100 * TLX_ITEMS[0].low, TLX_TO_100 * TLX_ITEMS[0].high),
                "sus": (0.0, 100.0)}


def validate_answers(answers: dict, items=ALL_ITEMS) -> dict:
    """``answers`` with every item present as an int in its range; else a ValueError
    naming the item and the allowed values (unknown keys are errors too)."""
    if not isinstance(answers, dict):
        raise TypeError(f"answers must be a dict item -> int, got {type(answers).__name__}")
    keys = {i.key for i in items}
    unknown = set(answers) - keys - {COMMENTS_KEY}
    if unknown:
        raise ValueError(f"answers has unknown items {sorted(unknown)}; allowed: {sorted(keys)}")
    out = {}
    for item in items:
        if item.key not in answers:
            raise ValueError(f"answers[{item.key!r}] is missing; allowed: an int in "
                             f"[{item.low}, {item.high}]")
        value = answers[item.key]
        ok = (isinstance(value, (int, np.integer)) and not isinstance(value, bool)) or (
            isinstance(value, float) and value.is_integer())
        if not ok or not item.low <= value <= item.high:
            raise ValueError(f"answers[{item.key!r}]={value!r} is invalid; allowed: an int in "
                             f"[{item.low}, {item.high}] ({item.low_label} .. {item.high_label})")
        out[item.key] = int(value)
    if COMMENTS_KEY in answers:
        out[COMMENTS_KEY] = str(answers[COMMENTS_KEY])
    return out


def raw_tlx(answers: dict) -> float:
    """Raw TLX: the mean of the six TLX scales, 0-20."""
    a = validate_answers({k: v for k, v in answers.items() if k.startswith("tlx_")}, TLX_ITEMS)
    return float(np.mean([a[i.key] for i in TLX_ITEMS]))


def sus_score(answers: dict) -> float:
    """Brooke's SUS score, 0-100."""
    a = validate_answers({k: v for k, v in answers.items() if k.startswith("sus_")}, SUS_ITEMS)
    total = sum((a[f"sus_{i}"] - 1) if i % 2 == 1 else (5 - a[f"sus_{i}"]) for i in range(1, 11))
    return 2.5 * total


def score_answers(answers: dict) -> dict:
    """``{"tlx_raw", "tlx_raw_100", "sus", "likelihood"}`` of a full set of answers."""
    a = validate_answers(answers)
    tlx = raw_tlx(a)
    return {"tlx_raw": tlx, "tlx_raw_100": TLX_TO_100 * tlx, "sus": sus_score(a),
            "likelihood": a["likelihood"]}


def plausible_answers(seed: int, workload: float = 0.4, usability: float = 0.6) -> dict:
    """A random, internally consistent answer set (for scripted participants and demos):
    TLX around ``workload`` of the scale, SUS agreeing with positive items around
    ``usability``."""
    rng = np.random.default_rng(seed)
    out = {}
    for item in TLX_ITEMS:
        out[item.key] = int(np.clip(round(rng.normal(20 * workload, 3)), 0, 20))
    for i, item in enumerate(SUS_ITEMS, start=1):
        agree = usability if i % 2 == 1 else 1 - usability
        out[item.key] = int(np.clip(round(rng.normal(1 + 4 * agree, 0.7)), 1, 5))
    out["likelihood"] = int(np.clip(round(rng.normal(1 + 4 * usability, 0.8)), 1, 5))
    return out


class QuestionnaireAborted(RuntimeError):
    """The participant quit during the questionnaire."""


class QuestionnaireForm:
    """Asks ``items`` one per screen, then an optional comments box.

    Keys: Left/Right move the mark (the first press puts it mid-scale), Home/End go to the
    ends, number keys 1-5 pick on a 5-point item, Enter confirms, Backspace goes back;
    a mouse click on the scale picks the nearest mark. Type comments, Enter to finish.
    """

    SCALE_X0, SCALE_X1, SCALE_Y = 120, 840, 360

    def __init__(self, items=ALL_ITEMS, comments: bool = True, title: str = "") -> None:
        self.items = tuple(items)
        self.comments = comments
        self.title = title
        self.index = 0
        self.values: dict[str, int] = {}
        self.selection: int | None = None
        self.comment_text = ""
        self.done = False

    @property
    def in_comments(self) -> bool:
        return self.index >= len(self.items)

    @property
    def answers(self) -> dict:
        out = dict(self.values)
        if self.comments:
            out[COMMENTS_KEY] = self.comment_text
        return out

    def tick_x(self, item: Item, value: int) -> int:
        n = item.high - item.low
        return int(round(self.SCALE_X0 + (self.SCALE_X1 - self.SCALE_X0) * (value - item.low) / n))

    def handle(self, event) -> None:
        import pygame

        if event.type == pygame.QUIT or (event.type == pygame.KEYDOWN and event.key == pygame.K_ESCAPE):
            raise QuestionnaireAborted("the participant quit the questionnaire")
        if self.in_comments:
            if event.type == pygame.TEXTINPUT:
                self.comment_text += event.text
            elif event.type == pygame.KEYDOWN and event.key == pygame.K_BACKSPACE:
                if self.comment_text:
                    self.comment_text = self.comment_text[:-1]
                else:
                    self._back()
            elif event.type == pygame.KEYDOWN and event.key in (pygame.K_RETURN, pygame.K_KP_ENTER):
                self.done = True
            return
        item = self.items[self.index]
        if event.type == pygame.KEYDOWN:
            mid = (item.low + item.high) // 2
            if event.key == pygame.K_LEFT:
                self.selection = mid if self.selection is None else max(item.low, self.selection - 1)
            elif event.key == pygame.K_RIGHT:
                self.selection = mid if self.selection is None else min(item.high, self.selection + 1)
            elif event.key == pygame.K_HOME:
                self.selection = item.low
            elif event.key == pygame.K_END:
                self.selection = item.high
            elif pygame.K_1 <= event.key <= pygame.K_9 and item.high - item.low == 4:
                value = event.key - pygame.K_1 + 1
                if item.low <= value <= item.high:
                    self.selection = value
            elif event.key in (pygame.K_RETURN, pygame.K_KP_ENTER) and self.selection is not None:
                self.values[item.key] = self.selection
                self.index += 1
                self.selection = self._stored()
                if self.in_comments and not self.comments:
                    self.done = True
            elif event.key == pygame.K_BACKSPACE:
                self._back()
        elif event.type == pygame.MOUSEBUTTONDOWN and abs(event.pos[1] - self.SCALE_Y) < 40:
            xs = [self.tick_x(item, v) for v in range(item.low, item.high + 1)]
            self.selection = item.low + int(np.argmin([abs(event.pos[0] - x) for x in xs]))

    def _stored(self):
        if self.in_comments:
            return None
        return self.values.get(self.items[self.index].key)

    def _back(self) -> None:
        if self.index > 0:
            self.index -= 1
            self.selection = self._stored()

    def _font(self, size: int):
        return font(size, self.__dict__.setdefault("_fonts", {}))

    def draw(self, surface) -> None:
        import pygame

        surface.fill((16, 18, 24))
        white, grey, accent = (235, 235, 235), (150, 150, 150), (80, 200, 120)
        total = len(self.items) + (1 if self.comments else 0)
        if self.in_comments:
            header = f"{self.title}  Comments ({total} of {total})"
            lines = ["Anything you want to tell us about this drive? (optional)"]
        else:
            item = self.items[self.index]
            header = f"{self.title}  {item.questionnaire} (question {self.index + 1} of {total})"
            lines = textwrap.wrap(item.text, 52)
        surface.blit(self._font(30).render(header.strip(), True, grey), (40, 30))
        for i, line in enumerate(lines):
            surface.blit(self._font(42).render(line, True, white), (60, 130 + 44 * i))
        if self.in_comments:
            box = pygame.Rect(60, 300, 840, 80)
            pygame.draw.rect(surface, (40, 44, 52), box)
            text = self.comment_text[-70:] + "_"
            surface.blit(self._font(32).render(text, True, white), (box.x + 12, box.y + 26))
            help_text = "Type, then Enter to finish.  Backspace deletes."
        else:
            item = self.items[self.index]
            y = self.SCALE_Y
            pygame.draw.line(surface, grey, (self.SCALE_X0, y), (self.SCALE_X1, y), 3)
            for v in range(item.low, item.high + 1):
                x = self.tick_x(item, v)
                tall = item.high - item.low <= 4 or v % 2 == 0
                pygame.draw.line(surface, grey, (x, y - (18 if tall else 10)), (x, y + (18 if tall else 10)), 2)
                if item.high - item.low <= 4:
                    label = self._font(34).render(str(v), True, white)
                    surface.blit(label, label.get_rect(center=(x, y + 42)))
            if self.selection is not None:
                pygame.draw.circle(surface, accent, (self.tick_x(item, self.selection), y), 14)
            lo = self._font(30).render(item.low_label, True, white)
            hi = self._font(30).render(item.high_label, True, white)
            surface.blit(lo, lo.get_rect(midtop=(self.SCALE_X0, y + 70)))
            surface.blit(hi, hi.get_rect(midtop=(self.SCALE_X1, y + 70)))
            help_text = "Left/Right (or click) to choose, Enter to confirm, Backspace to go back"
        surface.blit(self._font(26).render(help_text, True, grey), (40, 590))


class ScriptedAnswers:
    """Answers a form with key events, as a participant would (for tests and demos)."""

    def __init__(self, answers: dict) -> None:
        self.answers = validate_answers(answers)
        self._posted_for: int | None = None

    def events(self, form: QuestionnaireForm) -> list:
        import pygame

        if self._posted_for == form.index:
            return []
        self._posted_for = form.index
        if form.in_comments:
            text = self.answers.get(COMMENTS_KEY, "")
            return ([pygame.event.Event(pygame.TEXTINPUT, text=ch) for ch in text]
                    + [pygame.event.Event(pygame.KEYDOWN, key=pygame.K_RETURN)])
        item = form.items[form.index]
        value = self.answers[item.key]
        keys = [pygame.K_HOME] + [pygame.K_RIGHT] * (value - item.low) + [pygame.K_RETURN]
        return [pygame.event.Event(pygame.KEYDOWN, key=k) for k in keys]


def ask(surface, items=ALL_ITEMS, answerer: ScriptedAnswers | None = None, comments: bool = True,
        title: str = "", fps: float = 30.0, on_frame=None) -> dict:
    """Show the form until it is done; returns the validated answers.

    ``answerer`` posts scripted key events; ``fps`` 0 draws without waiting (tests).
    """
    import pygame

    form = QuestionnaireForm(items, comments=comments, title=title)
    clock = pygame.time.Clock()
    if hasattr(pygame.key, "start_text_input"):
        pygame.key.start_text_input()
    while not form.done:
        if answerer is not None:
            for e in answerer.events(form):
                pygame.event.post(e)
        for event in pygame.event.get():
            form.handle(event)
            if form.done:
                break
        form.draw(surface)
        pygame.display.flip()
        if on_frame is not None:
            on_frame(form)
        if fps:
            clock.tick(fps)
    return validate_answers(form.answers, items)
