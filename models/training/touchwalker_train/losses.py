"""The paper's five losses on raw (denormalised) x_t, y_t:

- L_rec: mean squared error of the normalised output;
- L_FK: squared joint-position error after forward kinematics (metres, in {t});
- L_dir: squared rotation-vector log of the avatar's predicted turn versus the facing input d;
- L_ct: foot sliding — a foot in contact at t and t+1 must not move (zero when it stays put);
- L_ct_trans: foot alignment — a contacting foot at t+1 lands on its input stance position.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .fk import ForwardKinematics


@dataclass
class Layout:
    """Offsets into x_t and y_t, read from the manifest."""

    history: int
    joints: int
    f: slice
    d: slice
    c: slice
    o: slice
    h: int
    r_out: slice

    @classmethod
    def from_manifest(cls, manifest: dict) -> "Layout":
        def seg(part, name):
            s = next(s for s in manifest["layout"][part] if s["name"] == name)
            return slice(s["offset"], s["offset"] + s["size"])

        return cls(
            history=manifest["k"] + 1,
            joints=len(manifest["layout"]["joints"]),
            f=seg("input", "f"),
            d=seg("input", "d"),
            c=seg("input", "c"),
            o=seg("output", "o"),
            h=seg("output", "h").start,
            r_out=seg("output", "r"),
        )

    def feet(self, x: torch.Tensor) -> torch.Tensor:
        """[B, history, 2, 5] foot features."""
        return x[:, self.f].view(-1, self.history, 2, 5)

    def current_positions(self, x: torch.Tensor) -> torch.Tensor:
        """Joint positions of frame t in {t}: [B, J, 3]."""
        per_frame = self.joints * 9
        last = x[:, self.c][:, (self.history - 1) * per_frame : (self.history - 1) * per_frame + self.joints * 3]
        return last.reshape(-1, self.joints, 3)

    def current_rotations(self, x: torch.Tensor) -> torch.Tensor:
        """Joint rotations (6D) of frame t: [B, J, 6]."""
        per_frame = self.joints * 9
        start = (self.history - 1) * per_frame + self.joints * 3
        return x[:, self.c][:, start : start + self.joints * 6].reshape(-1, self.joints, 6)

    def pose(self, fk: ForwardKinematics, y: torch.Tensor) -> torch.Tensor:
        """Joint positions at t+1 in {t} from y: [B, J, 3]."""
        r = y[:, self.r_out]
        root = torch.stack([r[:, 0], y[:, self.h], r[:, 1]], dim=-1)
        return fk(root, y[:, self.o].reshape(-1, self.joints, 6))


def wrap(angle: torch.Tensor) -> torch.Tensor:
    return torch.atan2(torch.sin(angle), torch.cos(angle))


def losses(
    layout: Layout,
    fk: ForwardKinematics,
    x: torch.Tensor,
    y_pred: torch.Tensor,
    y_true: torch.Tensor,
    y_std: torch.Tensor,
) -> dict[str, torch.Tensor]:
    """All five losses for a batch of raw inputs and outputs."""
    rec = (((y_pred - y_true) / y_std) ** 2).mean()
    pred_positions = layout.pose(fk, y_pred)
    with torch.no_grad():
        true_positions = layout.pose(fk, y_true)
    fk_loss = ((pred_positions - true_positions) ** 2).sum(-1).mean()

    d = x[:, layout.d]
    wanted = torch.atan2(d[:, 0], d[:, 1])
    turned = fk.heading(pred_positions)
    dir_loss = (wrap(turned - wanted) ** 2).mean()

    feet = layout.feet(x)
    contact_next = feet[:, -1, :, 4]
    contact_now = feet[:, -2, :, 4]
    pred_feet = fk.foot_points(pred_positions)
    now_feet = fk.foot_points(layout.current_positions(x))
    planted = contact_next * contact_now
    slide = ((pred_feet[..., [0, 2]] - now_feet[..., [0, 2]]) ** 2).sum(-1)
    ct = (slide * planted).sum() / planted.sum().clamp(min=1.0)
    stance = feet[:, -1, :, 0:2]
    miss = ((pred_feet[..., [0, 2]] - stance) ** 2).sum(-1)
    ct_trans = (miss * contact_next).sum() / contact_next.sum().clamp(min=1.0)
    return {"rec": rec, "fk": fk_loss, "dir": dir_loss, "ct": ct, "ct_trans": ct_trans}
