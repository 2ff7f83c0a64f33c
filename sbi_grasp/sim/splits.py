"""Object splits: which objects a split of an object set holds, and which may be trained on.

Three splits (:data:`SPLITS`):

* ``train`` — the objects to train on. A folder with a ``train/`` subfolder uses it, any other
  folder is used as it is; the objects of the held-out list (below) are left out whatever the
  folder, so training on VGN's ``pile/train`` uses "pile/train minus held-out".
* ``test`` — the evaluation objects: a folder's ``test/`` subfolder (VGN's ``packed/test``), or
  the folder itself.
* ``heldout`` — the project's own unseen-object validation set: the objects of the held-out list
  that the folder (or its ``train/`` subfolder) holds. On VGN's ``pile/train`` these are 38
  objects that neither the training split nor the shipped models (trained on ``packed/train``)
  ever saw.

The held-out list (``sbi_grasp/assets/splits/pile_heldout.txt``, one URDF name per line) is
fixed and committed. It was drawn by :func:`choose_heldout`: the pile/train objects that are not
in packed/train, sorted by name, of which ``round(0.2 · 189) = 38`` are chosen without
replacement by ``numpy.random.default_rng(HELDOUT_SEED)``. ``packed_test.txt`` beside it lists
VGN's 16 packed/test objects, so the guard below works without the VGN folders at hand.

Objects are identified by name (the URDF's file stem, VGN's object names).
:func:`check_trainable` refuses a set that holds a held-out or a packed/test object with
:class:`HeldOutObjectError`; the data generator calls it for every ``train`` split.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable
from importlib import resources

import numpy as np

__all__ = ["SPLITS", "HELDOUT_SEED", "HELDOUT_FRACTION", "HeldOutObjectError", "check_split",
           "heldout_names", "packed_test_names", "choose_heldout", "check_trainable"]

#: The splits an object set can be asked for.
SPLITS = ("train", "test", "heldout")
#: Seed of the draw of the held-out list (:func:`choose_heldout`).
HELDOUT_SEED = 20261215
#: Share of the pile-only objects held out.
HELDOUT_FRACTION = 0.2


class HeldOutObjectError(ValueError):
    """A training set that holds objects reserved for evaluation (held-out or packed/test)."""


def check_split(split: object) -> str:
    """``split`` if it is one of :data:`SPLITS`, else a ``ValueError``."""
    if not isinstance(split, str) or split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    return split


@functools.cache
def _read_list(file_name: str) -> frozenset[str]:
    text = resources.files("sbi_grasp").joinpath("assets", "splits", file_name).read_text()
    return frozenset(line.strip() for line in text.splitlines()
                     if line.strip() and not line.startswith("#"))


def heldout_names() -> frozenset[str]:
    """Names of the held-out objects (the committed list)."""
    return _read_list("pile_heldout.txt")


def packed_test_names() -> frozenset[str]:
    """Names of VGN's packed/test objects (the committed list)."""
    return _read_list("packed_test.txt")


def choose_heldout(pile_names: Iterable[str], packed_train_names: Iterable[str],
                   fraction: float = HELDOUT_FRACTION, seed: int = HELDOUT_SEED) -> list[str]:
    """The held-out draw: ``round(fraction · n)`` of the ``n`` pile objects not in packed/train.

    Args:
        pile_names: names of the pile/train objects.
        packed_train_names: names of the packed/train objects.
        fraction: share held out, in (0, 1).
        seed: seed of ``numpy.random.default_rng``.

    Returns:
        the chosen names, sorted.
    """
    if not 0 < fraction < 1:
        raise ValueError(f"fraction must be in (0, 1), got {fraction}")
    candidates = sorted(set(pile_names) - set(packed_train_names))
    k = round(fraction * len(candidates))
    if k < 1:
        raise ValueError(f"no object to hold out among {len(candidates)} candidates")
    chosen = np.random.default_rng(seed).choice(len(candidates), size=k, replace=False)
    return sorted(candidates[int(i)] for i in chosen)


def check_trainable(names: Iterable[str], set_name: str) -> None:
    """Refuse a training set holding held-out or packed/test objects.

    Raises:
        HeldOutObjectError: naming the set and up to five of the offending objects.
    """
    names = set(names)
    for reserved, what in ((heldout_names(), "held-out"), (packed_test_names(), "packed/test")):
        bad = sorted(names & reserved)
        if bad:
            shown = ", ".join(bad[:5]) + (", …" if len(bad) > 5 else "")
            raise HeldOutObjectError(
                f"object set {set_name!r} holds {len(bad)} {what} objects ({shown}); they are "
                "reserved for evaluation and are never trained on: use another folder, or the "
                "'heldout'/'test' split to evaluate on them")
