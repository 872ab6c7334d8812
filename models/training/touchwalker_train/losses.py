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


def _segment(manifest: dict, part: str, name: str) -> dict:
    for s in manifest["layout"][part]:
        if s["name"] == name:
            return s
    raise KeyError(f"no segment {name!r} in the manifest's {part} layout")


def _part(parent: dict, name: str) -> dict:
    for p in parent["parts"]:
        if p["name"] == name:
            return p
    raise KeyError(f"no part {name!r} in {parent['name']!r} of the manifest's layout")


def _span(s: dict, base: int = 0) -> slice:
    return slice(base + s["offset"], base + s["offset"] + s["size"])


@dataclass
class Layout:
    """Offsets into x_t and y_t and the widths inside each segment, all read from the manifest."""

    history: int
    joints: int
    f: slice
    d: slice
    c: slice
    o: slice
    h: int
    r_out: slice
    feet_count: int  # feet per frame of f
    foot_size: int  # values per foot per frame of f
    foot_position: slice  # within one foot's values
    foot_contact: int  # within one foot's values
    c_frame: int  # values per frame of c
    c_positions: slice  # within one frame of c
    c_rotations: slice  # within one frame of c
    position_size: int  # values per joint position
    rotation_size: int  # values per joint rotation (6D)
    origin: slice  # the avatar origin (x, z) within r_out

    @classmethod
    def from_manifest(cls, manifest: dict) -> "Layout":
        f, c = _segment(manifest, "input", "f"), _segment(manifest, "input", "c")
        o, r_out = _segment(manifest, "output", "o"), _segment(manifest, "output", "r")
        joints = len(manifest["layout"]["joints"])
        foot = f["parts"][0]
        positions, rotations = _part(c, "positions"), _part(c, "rotations")
        if len({p["size"] for p in f["parts"]}) != 1 or c["frames"] != f["frames"]:
            raise ValueError("the manifest's layout has feet of different sizes or histories of different lengths")
        return cls(
            history=f["frames"],
            joints=joints,
            f=_span(f),
            d=_span(_segment(manifest, "input", "d")),
            c=_span(c),
            o=_span(o),
            h=_segment(manifest, "output", "h")["offset"],
            r_out=_span(r_out),
            feet_count=len(f["parts"]),
            foot_size=foot["size"],
            foot_position=_span(_part(foot, "position")),
            foot_contact=_part(foot, "contact")["offset"],
            c_frame=c["size"] // c["frames"],
            c_positions=_span(positions),
            c_rotations=_span(rotations),
            position_size=positions["size"] // joints,
            rotation_size=_part(o, "rotations")["size"] // joints,
            origin=_span(_part(r_out, "origin")),
        )

    def feet(self, x: torch.Tensor) -> torch.Tensor:
        """[B, history, feet, foot values] foot features."""
        return x[:, self.f].view(-1, self.history, self.feet_count, self.foot_size)

    def _current(self, x: torch.Tensor, part: slice) -> torch.Tensor:
        start = (self.history - 1) * self.c_frame
        return x[:, self.c][:, start + part.start : start + part.stop]

    def current_positions(self, x: torch.Tensor) -> torch.Tensor:
        """Joint positions of frame t in {t}: [B, J, 3]."""
        return self._current(x, self.c_positions).reshape(-1, self.joints, self.position_size)

    def current_rotations(self, x: torch.Tensor) -> torch.Tensor:
        """Joint rotations (6D) of frame t: [B, J, 6]."""
        return self._current(x, self.c_rotations).reshape(-1, self.joints, self.rotation_size)

    def pose(self, fk: ForwardKinematics, y: torch.Tensor) -> torch.Tensor:
        """Joint positions at t+1 in {t} from y: [B, J, 3]."""
        origin = y[:, self.r_out][:, self.origin]
        root = torch.stack([origin[:, 0], y[:, self.h], origin[:, 1]], dim=-1)
        return fk(root, y[:, self.o].reshape(-1, self.joints, self.rotation_size))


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
    contact_next = feet[:, -1, :, layout.foot_contact]
    contact_now = feet[:, -2, :, layout.foot_contact]
    pred_feet = fk.foot_points(pred_positions)
    now_feet = fk.foot_points(layout.current_positions(x))
    planted = contact_next * contact_now
    slide = ((pred_feet[..., [0, 2]] - now_feet[..., [0, 2]]) ** 2).sum(-1)
    ct = (slide * planted).sum() / planted.sum().clamp(min=1.0)
    stance = feet[:, -1, :, layout.foot_position]
    miss = ((pred_feet[..., [0, 2]] - stance) ** 2).sum(-1)
    ct_trans = (miss * contact_next).sum() / contact_next.sum().clamp(min=1.0)
    return {"rec": rec, "fk": fk_loss, "dir": dir_loss, "ct": ct, "ct_trans": ct_trans}


def evaluate(model, layout, fk, x, y, rows, y_std, batch=4096) -> dict[str, float]:
    """The mean of each loss over `rows` of x and y (teacher forced), in batches."""
    totals: dict[str, float] = {}
    model.eval()
    with torch.no_grad():
        for start in range(0, len(rows), batch):
            idx = rows[start : start + batch]
            xb, yb = torch.from_numpy(x[idx]), torch.from_numpy(y[idx])
            parts = losses(layout, fk, xb, model(xb), yb, y_std)
            for k, v in parts.items():
                totals[k] = totals.get(k, 0.0) + float(v) * len(idx)
    model.train()
    return {k: v / max(1, len(rows)) for k, v in totals.items()}
