"""LOSO fold plans and per-epoch batch orders: host-side, deterministic, strategy-independent.

Everything random about a fold derives from (seed, fold id, purpose, epoch), so the vmapped and the
sequential strategies, and a resumed run, see exactly the same splits and batches.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from sonnet_jax.data.windows import reference_order

_VAL, _EPOCH = 1, 2


class GridPoint(NamedTuple):
    """One (gamma, learning rate) point of a sweep grid: the hyperparameters a slot may hold. A task of
    a run is a (point, fold) pair."""

    gamma: int
    lr: float

    @classmethod
    def of(cls, run) -> GridPoint:
        """The point a RunConfig describes."""
        return cls(int(run.model.gamma), float(run.train.lr))


@dataclass(frozen=True)
class FoldPlan:
    fold_id: int
    test_session: str
    train_idx: np.ndarray  # into the window arrays
    val_idx: np.ndarray
    test_idx: np.ndarray

    def to_dict(self) -> dict:
        return {
            "fold_id": self.fold_id,
            "test_session": self.test_session,
            "n_train": int(len(self.train_idx)),
            "n_val": int(len(self.val_idx)),
            "n_test": int(len(self.test_idx)),
        }


def reference_splits(
    label: np.ndarray, session: np.ndarray, *, seed: int, val_fraction: float = 0.2
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{session: (train_idx, val_idx)}: the reference's 80/20 splits of every LOSO fold, replayed.

    Both reference scripts (src/models/interleaved_net.py, tcn_model.py) seed numpy's global stream
    with the seed (``np.random.seed(seed)``, then Keras' ``set_random_seed(seed)``, which seeds it
    again with the same value), draw ``list(KFold(n_splits=10, shuffle=True).split(X, y))`` once over
    all N windows (one shuffle of N indices, whatever the split mode), and then, per LOSO fold in
    sorted session order, ``train_test_split(range(len(F)), y_F, test_size=val_fraction)`` with no
    random_state: one permutation of the fold's windows F (every window not in the test session, in
    the reference's array order: all positives, then all negatives); the first
    ``ceil(val_fraction * len(F))`` of it are the validation windows, the rest the training windows,
    both in the permutation's order. Replayed here with ``np.random.RandomState(seed)``, the global
    stream's own generator; nothing else draws from that stream between those calls (read in the
    reference code; the Keras layers, fit and wandb calls between folds draw from TensorFlow's and
    Python's generators)."""
    label, session = np.asarray(label), np.asarray(session)
    if len(label) != len(session):
        raise ValueError(f"reference_splits: {len(label)} labels for {len(session)} windows")
    rs = np.random.RandomState(seed)
    rs.shuffle(np.arange(len(label)))  # KFold(shuffle=True).split: one shuffle of every window's index
    order = reference_order(label)
    out = {}
    for s in sorted(set(session.tolist())):
        fold = order[session[order] != s]
        perm = rs.permutation(len(fold))
        n_val = math.ceil(val_fraction * len(fold))
        out[s] = fold[perm[n_val:]], fold[perm[:n_val]]
    return out


def plan_folds(
    session: np.ndarray,
    *,
    seed: int,
    val_fraction: float = 0.2,
    val_split: str = "random",
    test_sessions: list[str] | None = None,
    validation: str = "split",
    label: np.ndarray | None = None,
    reference_val_order: bool = False,
) -> list[FoldPlan]:
    """One fold per test session. Validation data come from the training sessions only, except with
    ``validation="test-session"`` (the reference TCN's leak, src/models/tcn_model.py): the split of the
    training sessions is made as usual (the same training windows) and the validation windows are the
    test session's own, in cache order, or with ``reference_val_order`` in the reference's order (all
    its positives, then its negatives: tcn_model.py's test arrays; what a batch-mean F1 sees).

    ``val_split="reference"`` replays the reference's splits (:func:`reference_splits`, needs
    ``label``): training and validation windows in its permutation's order."""
    if validation not in ("split", "test-session"):
        raise ValueError(f"validation must be 'split' or 'test-session', got {validation!r}")
    if (val_split == "reference" or reference_val_order) and label is None:
        raise ValueError("val_split='reference' and reference_val_order need the windows' labels")
    session = np.asarray(session)
    all_sessions = sorted(set(session.tolist()))
    if len(all_sessions) < 3:
        raise ValueError(f"LOSO needs at least 3 sessions, got {all_sessions}")
    tests = all_sessions if test_sessions is None else list(test_sessions)
    unknown = sorted(set(tests) - set(all_sessions))
    if unknown:
        raise ValueError(f"unknown test session(s) {unknown}; the data hold {all_sessions}")
    replay = reference_splits(label, session, seed=seed, val_fraction=val_fraction) if val_split == "reference" else {}
    plans = []
    for fold_id, s in enumerate(all_sessions):
        if s not in tests:
            continue
        test_idx = np.nonzero(session == s)[0]
        rest = np.nonzero(session != s)[0]
        rng = np.random.default_rng([seed, fold_id, _VAL])
        if val_split == "reference":
            train_idx, val_idx = replay[s]
        elif val_split == "random":
            perm = rng.permutation(rest)
            n_val = max(1, int(round(val_fraction * len(rest))))
            val_idx, train_idx = np.sort(perm[:n_val]), np.sort(perm[n_val:])
        else:
            others = [o for o in all_sessions if o != s]
            n_val = max(1, int(round(val_fraction * len(others))))
            val_s = rng.choice(others, size=n_val, replace=False)
            in_val = np.isin(session[rest], val_s)
            val_idx, train_idx = rest[in_val], rest[~in_val]
        if validation == "test-session":
            val_idx = test_idx[reference_order(label[test_idx])] if reference_val_order else test_idx
        plans.append(FoldPlan(fold_id, s, train_idx, val_idx, test_idx))
    return plans


def steps_per_epoch(n_train: int, batch_size: int) -> int:
    return max(1, -(-n_train // batch_size))


def epoch_batches(plan: FoldPlan, *, seed: int, epoch: int, batch_size: int) -> np.ndarray:
    """(steps, batch_size) window indices: a fresh permutation of the fold's training windows;
    the last batch is filled up from the start of the permutation (no window dropped, every
    batch full, so batch-norm statistics never see padding)."""
    rng = np.random.default_rng([seed, plan.fold_id, _EPOCH, epoch])
    perm = rng.permutation(plan.train_idx)
    steps = steps_per_epoch(len(perm), batch_size)
    reps = -(-steps * batch_size // len(perm))
    return np.tile(perm, reps)[: steps * batch_size].reshape(steps, batch_size)


def padded(idx_list: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Index lists of unequal length -> (K, V) int32 indices (0 past each list's end) and their mask."""
    V = max(1, max(len(i) for i in idx_list))
    out = np.zeros((len(idx_list), V), np.int32)
    mask = np.zeros((len(idx_list), V), bool)
    for k, i in enumerate(idx_list):
        out[k, : len(i)] = i
        mask[k, : len(i)] = True
    return out, mask
