"""The paper's Table 2, transcribed exactly, and the map from its network IDs to our controllers.

Source: ``shared/seed/000_5d044796c0c4655e.txt``, section "Results", Table 2: each row is 20
insertions on the real robot with random initial peg and hole positions. Network ``x.y`` is the
controller ``y`` trained with the multi-step-ahead loss of horizon ``K = x``:

====  =====================  ==============================
 y    controller (ours)      paper's "Model Description"
====  =====================  ==============================
 1    ``resnet``             ResNet
 2    ``resnet+ee+ft``       ResNet + ee + FT
 3    ``resnet+ee``          ResNet + ee
 4    ``resnet+ft``          ResNet + FT
 5    ``resnet+ee+ft-feat``  ResNet + ee + FT features
 6    ``resnet+ee-feat``     ResNet + ee features
 7    ``resnet+ft-feat``     ResNet + FT features
====  =====================  ==============================

The EEf controller (``eef``) was tested too but its numbers are not reported (the paper says it
"performed poorly ... the force measurements were exceeding the limits", i.e. force aborts).
"""

from __future__ import annotations

from dataclasses import dataclass

CONTROLLER_ORDER: tuple[str, ...] = (
    "resnet", "resnet+ee+ft", "resnet+ee", "resnet+ft", "resnet+ee+ft-feat", "resnet+ee-feat", "resnet+ft-feat",
)
"""Our controller for sub-ID ``y`` is ``CONTROLLER_ORDER[y - 1]``."""

HORIZONS: tuple[int, ...] = (1, 2, 3)
EPISODES_PER_ROW = 20
"""Insertions behind each row of the paper's table."""


@dataclass(frozen=True)
class PaperRow:
    """One row of Table 2: percentages of 20 insertions (full + partial + touch = 100)."""

    network_id: str
    description: str
    full: int
    partial: int
    touch: int
    goal_independent: bool

    @property
    def horizon(self) -> int:
        """The row's K (the ID's first number)."""
        return int(self.network_id.split(".")[0])

    @property
    def controller(self) -> str:
        """The row's controller name (the ID's second number, in :data:`CONTROLLER_ORDER`)."""
        return CONTROLLER_ORDER[int(self.network_id.split(".")[1]) - 1]


TABLE2: tuple[PaperRow, ...] = (
    PaperRow("1.1", "1-step-ahead ResNet", 30, 0, 70, True),
    PaperRow("1.2", "1-step-ahead ResNet + ee + FT", 55, 15, 30, False),
    PaperRow("1.3", "1-step-ahead ResNet + ee", 50, 0, 50, False),
    PaperRow("1.4", "1-step-ahead ResNet + FT", 75, 0, 25, True),
    PaperRow("1.5", "1-step-ahead ResNet + ee + FT features", 55, 10, 35, False),
    PaperRow("1.6", "1-step-ahead ResNet + ee features", 45, 20, 35, False),
    PaperRow("1.7", "1-step-ahead ResNet + FT features", 70, 0, 30, True),
    PaperRow("2.1", "2-step-ahead ResNet", 95, 0, 5, True),
    PaperRow("2.2", "2-step-ahead ResNet + ee + FT", 100, 0, 0, False),
    PaperRow("2.3", "2-step-ahead ResNet + ee", 75, 5, 20, False),
    PaperRow("2.4", "2-step-ahead ResNet + FT", 100, 0, 0, True),
    PaperRow("2.5", "2-step-ahead ResNet + ee + FT features", 85, 5, 10, False),
    PaperRow("2.6", "2-step-ahead ResNet + ee features", 80, 0, 20, False),
    PaperRow("2.7", "2-step-ahead ResNet + FT features", 95, 0, 5, True),
    PaperRow("3.1", "3-step-ahead ResNet", 85, 0, 15, True),
    PaperRow("3.2", "3-step-ahead ResNet + ee + FT", 100, 0, 0, False),
    PaperRow("3.3", "3-step-ahead ResNet + ee", 100, 0, 0, False),
    PaperRow("3.4", "3-step-ahead ResNet + FT", 80, 0, 20, True),
    PaperRow("3.5", "3-step-ahead ResNet + ee + FT features", 85, 5, 10, False),
    PaperRow("3.6", "3-step-ahead ResNet + ee features", 90, 0, 10, False),
    PaperRow("3.7", "3-step-ahead ResNet + FT features", 100, 0, 0, True),
)
"""Table 2 in the paper's order."""

EEF_NOTE = "not reported (performed poorly: force limit exceeded)"


def network_id(controller: str, horizon: int) -> str:
    """The paper's ID ``K.y`` of ``controller`` trained with horizon ``K``."""
    return f"{horizon}.{CONTROLLER_ORDER.index(controller) + 1}"


def paper_row(network: str) -> PaperRow:
    """The row of Table 2 with ID ``network`` (``KeyError`` if there is none)."""
    for row in TABLE2:
        if row.network_id == network:
            return row
    raise KeyError(network)
