"""The paper's own numbers, printed beside ours in the report.

From Wang, Wang, Min (IROS 2022), ``reference/fapl-paper.tex``:

- **Table 1** ("Outcome: time (second) and discomfort frequency (DisFq.)", label
  ``tab:table1``): navigation time in seconds and discomfort frequency per method at 5, 10
  and 15 humans. ORCA is not in it ("due to its extremely high collision rate").
- **Which RGL**: the paper does not say whether its RGL row is RGL's value network with a
  one-step look-ahead or its model-predictive variant, nor any planning depth or width
  (its Sec. on Fig. 5 calls RGL "a model-based RL built based upon global robot FoV and
  precise perception of human velocity"); the numbers stay beside our ``rgl`` row, and
  ``rgl-mp`` (d = 2, w = 2) has none.
- **Fig. 5** (success / collision / time-out rates per setting) is an image; the .tex holds
  no numbers for it, so the report has none to print beside ours.
"""

from __future__ import annotations

__all__ = ["PAPER_TABLE1", "PAPER_HUMANS", "paper_value"]

#: The crowd sizes of the paper's settings.
PAPER_HUMANS = (5, 10, 15)

#: The paper's Table 1: method -> {"time": (5, 10, 15 humans), "discomfort": (...)}.
PAPER_TABLE1: dict[str, dict[str, tuple[float, float, float]]] = {
    "cadrl": {"time": (29.4, 34.7, 41.3), "discomfort": (0.203, 0.258, 0.435)},
    "sarl": {"time": (27.3, 32.5, 38.7), "discomfort": (0.137, 0.172, 0.251)},
    "rgl": {"time": (22.9, 27.4, 32.7), "discomfort": (0.288, 0.354, 0.474)},
    "apl": {"time": (24.2, 28.7, 31.9), "discomfort": (0.029, 0.043, 0.061)},
    "fapl": {"time": (25.3, 30.1, 34.1), "discomfort": (0.018, 0.025, 0.048)},
}


def paper_value(method: str, quantity: str, humans: int) -> float | None:
    """Table 1's ``quantity`` ("time" | "discomfort") for ``method`` at ``humans``, or None
    where the paper gives none (ORCA, another crowd size)."""
    row = PAPER_TABLE1.get(method)
    if row is None or humans not in PAPER_HUMANS:
        return None
    return row[quantity][PAPER_HUMANS.index(humans)]
