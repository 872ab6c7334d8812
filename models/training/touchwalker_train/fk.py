"""Differentiable forward kinematics built from the manifest's skeleton, and 6D rotations.

6D layout matches `motion/src/rotation.rs`: the first two matrix columns; Gram-Schmidt decodes.
"""
from __future__ import annotations

import torch


def matrix_from_6d(v: torch.Tensor) -> torch.Tensor:
    """[..., 6] -> [..., 3, 3] rotation matrices whose columns are (a, b, a x b)."""
    c0, c1 = v[..., 0:3], v[..., 3:6]
    a = torch.nn.functional.normalize(c0, dim=-1, eps=1e-8)
    b = torch.nn.functional.normalize(c1 - (a * c1).sum(-1, keepdim=True) * a, dim=-1, eps=1e-8)
    c = torch.cross(a, b, dim=-1)
    return torch.stack([a, b, c], dim=-1)


class ForwardKinematics(torch.nn.Module):
    """Poses the manifest skeleton: root position + per-joint 6D rotations -> joint positions."""

    def __init__(self, skeleton: dict):
        super().__init__()
        self.parents = [int(p) for p in skeleton["parents"]]
        self.register_buffer("offsets", torch.tensor(skeleton["offsets_m"], dtype=torch.float32))
        roles = skeleton["roles"]
        self.pelvis = roles["pelvis"]
        self.hips = roles["hips"]
        self.feet = roles["feet"]
        self.toes = roles["toes"]

    def forward(self, root_position: torch.Tensor, rotations_6d: torch.Tensor) -> torch.Tensor:
        """root_position [B, 3], rotations_6d [B, J, 6] -> positions [B, J, 3]."""
        local = matrix_from_6d(rotations_6d)
        positions: list[torch.Tensor] = []
        world: list[torch.Tensor] = []
        for j, parent in enumerate(self.parents):
            if parent < 0:
                positions.append(root_position)
                world.append(local[:, j])
            else:
                positions.append(positions[parent] + (world[parent] @ self.offsets[j]))
                world.append(world[parent] @ local[:, j])
        return torch.stack(positions, dim=1)

    def foot_points(self, positions: torch.Tensor) -> torch.Tensor:
        """[B, J, 3] -> [B, 2, 3]: the midpoint of ankle and toe per foot (the contact point)."""
        return torch.stack(
            [(positions[:, self.feet[s]] + positions[:, self.toes[s]]) * 0.5 for s in range(2)], dim=1
        )

    def heading(self, positions: torch.Tensor) -> torch.Tensor:
        """[B, J, 3] -> [B]: yaw of the avatar frame the hips define (x from right to left hip)."""
        across = positions[:, self.hips[0]] - positions[:, self.hips[1]]
        return torch.atan2(-across[:, 2], across[:, 0])
