"""LOSO fold plans and per-epoch batch orders: host-side, deterministic, strategy-independent.

Everything random about a fold derives from (seed, fold id, purpose, epoch), so the vmapped and the
sequential strategies, and a resumed run, see exactly the same splits and batches.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_VAL, _EPOCH = 1, 2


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


def plan_folds(
    session: np.ndarray,
    *,
    seed: int,
    val_fraction: float = 0.2,
    val_split: str = "random",
    test_sessions: list[str] | None = None,
    validation: str = "split",
) -> list[FoldPlan]:
    """One fold per test session. Validation data come from the training sessions only, except with
    ``validation="test-session"`` (the reference TCN's leak, src/models/tcn_model.py): the split of the
    training sessions is made as usual (the same training windows) and the validation windows are the
    test session's own."""
    if validation not in ("split", "test-session"):
        raise ValueError(f"validation must be 'split' or 'test-session', got {validation!r}")
    session = np.asarray(session)
    all_sessions = sorted(set(session.tolist()))
    if len(all_sessions) < 3:
        raise ValueError(f"LOSO needs at least 3 sessions, got {all_sessions}")
    tests = all_sessions if test_sessions is None else list(test_sessions)
    unknown = sorted(set(tests) - set(all_sessions))
    if unknown:
        raise ValueError(f"unknown test session(s) {unknown}; the data hold {all_sessions}")
    plans = []
    for fold_id, s in enumerate(all_sessions):
        if s not in tests:
            continue
        test_idx = np.nonzero(session == s)[0]
        rest = np.nonzero(session != s)[0]
        rng = np.random.default_rng([seed, fold_id, _VAL])
        if val_split == "random":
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
            val_idx = test_idx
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
