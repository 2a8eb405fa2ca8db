"""Reward-model labels of the Go2 datasets: one scalar per window of L steps, higher is better.

``base_height``     m. Mean over the window's L time points of the dataset's ``base_height`` label
                    (trunk height above the ground under it), aligned with ``state[t + j]``.
``mech_energy``     J, **negated**: ``-sum_j mech_power[t + j + 1] * dt`` over the L actions of the
                    window (``mech_power`` of time point ``t + j + 1`` is the mean over the substeps of
                    sum_joints |tau qdot| produced by action ``a[t + j]``, hence label offset 1), so that
                    a larger value is the better (cheaper) trajectory.
``foot_clearance``  m. Mean height of the swing feet above a local ground reference, over every
                    (time point, foot) of the window whose foot is not in contact (``foot_contact``
                    False). The reference at a time point is the mean ``z`` of ``foot_pos`` over the
                    feet in contact then, or the lowest foot's ``z`` when none is in contact; a swing
                    foot's clearance is ``max(z_foot - reference, 0)``. Well defined on slopes and rough
                    ground (no height map). A window without swing steps has clearance 0.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dmpc.robots import RewardLabel


def base_height(ds: Any, window: int, dt: float, index: np.ndarray) -> np.ndarray:
    """(N,) mean base height over each window, m."""
    return ds.labels("base_height", window, index=index).astype(np.float64).mean(axis=1)


def mech_energy(ds: Any, window: int, dt: float, index: np.ndarray) -> np.ndarray:
    """(N,) minus the mechanical energy of each window's L actions, J."""
    power = ds.labels("mech_power", window, offset=1, index=index).astype(np.float64)
    return -power.sum(axis=1) * float(dt)


def foot_clearance(ds: Any, window: int, dt: float, index: np.ndarray) -> np.ndarray:
    """(N,) mean swing-foot clearance of each window, m."""
    z = ds.labels("foot_pos", window, index=index).astype(np.float64)[..., 2]  # (N, L, 4)
    contact = ds.labels("foot_contact", window, index=index).astype(bool)  # (N, L, 4)
    return swing_clearance(z, contact)


def swing_clearance(z: np.ndarray, contact: np.ndarray) -> np.ndarray:
    """(N, L, F) foot heights and contact flags -> (N,) mean swing clearance (see the module docstring)."""
    n_contact = contact.sum(axis=-1)  # (N, L)
    stance_mean = np.where(contact, z, 0.0).sum(axis=-1) / np.maximum(n_contact, 1)
    reference = np.where(n_contact > 0, stance_mean, z.min(axis=-1))  # (N, L)
    clearance = np.clip(z - reference[..., None], 0.0, None)
    swing = ~contact
    total = np.where(swing, clearance, 0.0).sum(axis=(1, 2))
    count = swing.sum(axis=(1, 2))
    return np.where(count > 0, total / np.maximum(count, 1), 0.0)


def reward_labels() -> dict[str, RewardLabel]:
    """The labels ``dmpc train-reward --label NAME`` can fit on a Go2 dataset."""
    return {
        "base_height": RewardLabel(("base_height",), "m", "mean base height above the ground over the window",
                                   base_height),
        "mech_energy": RewardLabel(("mech_power",), "J", "minus the mechanical energy sum_t mech_power * dt of "
                                                         "the window's actions", mech_energy),
        "foot_clearance": RewardLabel(("foot_pos", "foot_contact"), "m", "mean swing-foot height above the "
                                                                        "stance feet's mean height", foot_clearance),
    }
