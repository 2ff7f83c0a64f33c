"""Early stopping on a validation loss, shared by the occupancy and ratio trainers."""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

from torch import nn

__all__ = ["EarlyStopping"]


class EarlyStopping:
    """Keeps the parameters of the epoch with the lowest validation loss; says when to stop.

    Args:
        modules: the networks whose parameters are kept (restored together).
        patience: epochs without a lower validation loss before stopping.
    """

    def __init__(self, modules: Sequence[nn.Module], patience: int) -> None:
        self.modules = list(modules)
        self.patience = patience
        self.best = math.inf
        self.best_epoch: int | None = None
        self.stopped = False
        self._state: list[dict] | None = None
        self._bad_epochs = 0

    def update(self, epoch: int, val_loss: float) -> bool:
        """Record an epoch's validation loss; True when training should stop now."""
        if val_loss < self.best:
            self.best, self.best_epoch, self._bad_epochs = val_loss, epoch, 0
            self._state = [copy.deepcopy(m.state_dict()) for m in self.modules]
            return False
        self._bad_epochs += 1
        self.stopped = self._bad_epochs >= self.patience
        return self.stopped

    def restore(self) -> bool:
        """Load the best epoch's parameters back; False when no epoch was validated."""
        if self._state is None:
            return False
        for module, state in zip(self.modules, self._state, strict=True):
            module.load_state_dict(state)
        return True
