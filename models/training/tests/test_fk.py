"""The differentiable FK and the 6D decoding agree with the Rust feature code's tensors."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from touchwalker_train.fk import matrix_from_6d

TOLERANCE_M = 1e-5


def history_frames(layout, x: torch.Tensor):
    """x's `c` as per-frame (positions [B, J, 3], 6D rotations [B, J, 6]), oldest first."""
    j = layout.joints
    c = x[:, layout.c].reshape(-1, layout.history, j * 9)
    return [(c[:, h, : j * 3].reshape(-1, j, 3), c[:, h, j * 3 :].reshape(-1, j, 6)) for h in range(layout.history)]


def test_matrix_from_6d_decodes_the_first_two_columns():
    # A rotation of 0.7 rad about y: columns (cos, 0, -sin), (0, 1, 0), (sin, 0, cos).
    a = 0.7
    expected = torch.tensor([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])
    six = torch.cat([expected[:, 0], expected[:, 1]])
    assert torch.allclose(matrix_from_6d(six[None]), expected[None], atol=1e-6)
    # Gram-Schmidt: scaling and skewing the second column does not change the decoded rotation.
    skewed = torch.cat([3.0 * expected[:, 0], 0.5 * expected[:, 1] + 0.2 * expected[:, 0]])
    assert torch.allclose(matrix_from_6d(skewed[None]), expected[None], atol=1e-6)


def test_fk_of_the_last_frame_reproduces_the_rust_positions(dataset, layout, fk):
    x = torch.from_numpy(dataset.x)
    positions = layout.current_positions(x)
    rotations = layout.current_rotations(x)
    # Frame t's avatar frame has its origin under the pelvis: the root is at (0, h, 0) in {t}.
    assert positions[:, 0, [0, 2]].abs().max() < 1e-5
    posed = fk(positions[:, 0], rotations)
    error = (posed - positions).abs().max().item()
    assert error < TOLERANCE_M, f"FK differs from the Rust positions by {error:.2e} m"
    # Not trivially true: a different skeleton (one bone longer) moves the positions.
    from touchwalker_train.fk import ForwardKinematics

    skeleton = dict(dataset.manifest["skeleton"])
    offsets = [list(o) for o in skeleton["offsets_m"]]
    offsets[14] = [v * 1.1 for v in offsets[14]]  # LowerLeg_L
    skeleton["offsets_m"] = offsets
    assert (ForwardKinematics(skeleton)(positions[:, 0], rotations) - positions).abs().max() > 0.01


def test_fk_of_every_history_frame_reproduces_its_positions(dataset, layout, fk):
    x = torch.from_numpy(dataset.x[::7])
    for h, (positions, rotations) in enumerate(history_frames(layout, x)):
        error = (fk(positions[:, 0], rotations) - positions).abs().max().item()
        assert error < TOLERANCE_M, f"history frame {h}: FK off by {error:.2e} m"


def next_sample_pairs(dataset, frames):
    """Indices i whose sample i + 1 is frame t+1 of the same clip."""
    same = (dataset.clip[1:] == dataset.clip[:-1]) & (frames[1:] == frames[:-1] + 1)
    return np.flatnonzero(same)


def test_y_poses_the_next_frame(dataset, frames, layout, fk):
    """FK of y (in {t}) equals the next sample's frame-t positions (in {t+1}) moved into {t} by y's r."""
    i = next_sample_pairs(dataset, frames)
    assert len(i) > 0.9 * len(dataset.clip)
    x, y = torch.from_numpy(dataset.x), torch.from_numpy(dataset.y)
    predicted = layout.pose(fk, y[i])  # t+1 in {t}
    in_next = layout.current_positions(x[i + 1])  # t+1 in {t+1}
    r = y[i][:, layout.r_out]
    px, pz, s, c = (r[:, k, None] for k in range(4))
    # world_from_local of {t+1} inside {t}: a yaw by the turn, then the origin offset.
    moved = torch.stack(
        [
            c * in_next[..., 0] + s * in_next[..., 2] + px,
            in_next[..., 1],
            -s * in_next[..., 0] + c * in_next[..., 2] + pz,
        ],
        dim=-1,
    )
    error = (moved - predicted).abs().max().item()
    assert error < TOLERANCE_M, f"y's pose differs from the next frame by {error:.2e} m"
    # The heading of y's posed hips is y's turn, which is also the facing input d.
    turn = torch.atan2(r[:, 2], r[:, 3])
    assert (fk.heading(predicted) - turn).abs().max() < 1e-4
    d = x[i][:, layout.d]
    assert (torch.atan2(d[:, 0], d[:, 1]) - turn).abs().max() < 1e-4


def test_y_velocities_are_the_position_change(dataset, layout, fk):
    x, y = torch.from_numpy(dataset.x), torch.from_numpy(dataset.y)
    v = y[:, dataset.segment("output", "v")].reshape(-1, layout.joints, 3)
    step = layout.pose(fk, y) - layout.current_positions(x)
    fps = dataset.manifest["fps"]
    assert (v / fps - step).abs().max() < 1e-4


@pytest.mark.parametrize("side", [0, 1])
def test_stance_inputs_are_the_foot_points(dataset, layout, fk, side):
    """f's stance position at t+1 is the foot point of y's pose where the foot is in contact."""
    x, y = torch.from_numpy(dataset.x), torch.from_numpy(dataset.y)
    feet = layout.feet(x)
    contact = feet[:, -1, side, 4] > 0.5
    assert contact.sum() > 20
    points = fk.foot_points(layout.pose(fk, y))[:, side][:, [0, 2]]
    assert (points[contact] - feet[contact, -1, side, 0:2]).abs().max() < TOLERANCE_M
    assert (feet[~contact, -1, side] == 0).all(), "a swing foot's entries are zero"
