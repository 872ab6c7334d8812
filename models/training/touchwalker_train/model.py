"""TouchWalker-MotionNet: a GRU TransNet for root motion and a MoE-GRU PoseNet, plus ablations.

One call maps x_t to y_t (normalised inside the exported graph); all recurrence runs over the
k+1 history steps inside x_t, so the runtime keeps no hidden state between frames.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn


@dataclass
class ModelConfig:
    history: int  # k + 1
    foot_values: int  # per frame: 2 feet x 5
    root_values: int  # per frame: 4
    pose_size: int  # size of c
    output_size: int  # size of y
    root_output: int = 4
    experts: int = 8
    expert_hidden: int = 128
    gru_hidden: int = 32
    transnet: bool = True  # ablation: without TransNet, PoseNet predicts the root too
    gru: bool = True  # ablation: fully connected instead of recurrent TransNet / gating

    def to_dict(self) -> dict:
        return asdict(self)


class UnrolledGRU(nn.Module):
    """A multi-layer GRU written out step by step (exports to plain ONNX MatMuls)."""

    def __init__(self, input_size: int, hidden: int, layers: int):
        super().__init__()
        self.hidden = hidden
        self.input_maps = nn.ModuleList(nn.Linear(input_size if i == 0 else hidden, 3 * hidden) for i in range(layers))
        self.hidden_maps = nn.ModuleList(nn.Linear(hidden, 3 * hidden) for _ in range(layers))

    def forward(self, sequence: torch.Tensor) -> torch.Tensor:
        """[B, T, I] -> the last layer's final hidden state [B, H]."""
        inputs = [sequence[:, t] for t in range(sequence.shape[1])]
        for input_map, hidden_map in zip(self.input_maps, self.hidden_maps):
            h = inputs[0].new_zeros(inputs[0].shape[0], self.hidden)
            outputs = []
            for x in inputs:
                gi, gh = input_map(x), hidden_map(h)
                ir, iz, inn = gi.chunk(3, dim=-1)
                hr, hz, hn = gh.chunk(3, dim=-1)
                r = torch.sigmoid(ir + hr)
                z = torch.sigmoid(iz + hz)
                n = torch.tanh(inn + r * hn)
                h = (1 - z) * n + z * h
                outputs.append(h)
            inputs = outputs
        return inputs[-1]


class SequenceEncoder(nn.Module):
    """GRU over the history, or (ablation) an MLP over the flattened history."""

    def __init__(self, step_size: int, steps: int, hidden: int, layers: int, recurrent: bool):
        super().__init__()
        self.recurrent = recurrent
        if recurrent:
            self.net = UnrolledGRU(step_size, hidden, layers)
        else:
            self.net = nn.Sequential(nn.Linear(step_size * steps, hidden), nn.ELU(), nn.Linear(hidden, hidden), nn.ELU())

    def forward(self, sequence: torch.Tensor) -> torch.Tensor:
        return self.net(sequence) if self.recurrent else self.net(sequence.flatten(1))


class MixtureLayer(nn.Module):
    """K experts' linear layers in one MatMul, pre-activations blended by the gating weights."""

    def __init__(self, experts: int, inputs: int, outputs: int):
        super().__init__()
        self.experts, self.outputs = experts, outputs
        self.weight = nn.Parameter(torch.empty(inputs, experts * outputs))
        self.bias = nn.Parameter(torch.zeros(experts, outputs))
        bound = 1.0 / inputs**0.5
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, x: torch.Tensor, gate: torch.Tensor) -> torch.Tensor:
        pre = (x @ self.weight).view(x.shape[0], self.experts, self.outputs) + self.bias
        return (gate.unsqueeze(-1) * pre).sum(1)


class MotionNet(nn.Module):
    """x_t (normalised) -> y_t (normalised)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = c = config
        foot_step = c.foot_values
        if c.transnet:
            self.transnet = SequenceEncoder(foot_step + c.root_values, c.history, c.gru_hidden, 2, c.gru)
            self.root_head = nn.Linear(c.gru_hidden, c.root_output)
        self.gating = SequenceEncoder(foot_step, c.history, c.gru_hidden, 1, c.gru)
        self.gate_head = nn.Linear(c.gru_hidden, c.experts)
        pose_out = c.output_size - (c.root_output if c.transnet else 0)
        expert_in = foot_step + 2 + c.pose_size + (c.root_output if c.transnet else c.root_values * c.history)
        self.layer1 = MixtureLayer(c.experts, expert_in, c.expert_hidden)
        self.layer2 = MixtureLayer(c.experts, c.expert_hidden, c.expert_hidden)
        self.layer3 = MixtureLayer(c.experts, c.expert_hidden, pose_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c = self.config
        n_f = c.history * c.foot_values
        f = x[:, :n_f].view(-1, c.history, c.foot_values)
        d = x[:, n_f : n_f + 2]
        r = x[:, n_f + 2 : n_f + 2 + c.history * c.root_values].view(-1, c.history, c.root_values)
        pose = x[:, n_f + 2 + c.history * c.root_values :]
        gate = torch.softmax(self.gate_head(self.gating(f)), dim=-1)
        if c.transnet:
            root = self.root_head(self.transnet(torch.cat([f, r], dim=-1)))
            expert_in = torch.cat([f[:, -1], d, root, pose], dim=-1)
        else:
            expert_in = torch.cat([f[:, -1], d, r.flatten(1), pose], dim=-1)
        h = nn.functional.elu(self.layer1(expert_in, gate))
        h = nn.functional.elu(self.layer2(h, gate))
        out = self.layer3(h, gate)
        return torch.cat([root, out], dim=-1) if c.transnet else out


class NormalisedMotionNet(nn.Module):
    """The exported graph: raw x_t in, raw y_t out, normalisation inside."""

    def __init__(self, net: MotionNet, x_mean, x_std, y_mean, y_std):
        super().__init__()
        self.net = net
        for name, value in [("x_mean", x_mean), ("x_std", x_std), ("y_mean", y_mean), ("y_std", y_std)]:
            self.register_buffer(name, torch.as_tensor(value, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net((x - self.x_mean) / self.x_std) * self.y_std + self.y_mean


def config_for(manifest: dict, **overrides) -> ModelConfig:
    layout = manifest["layout"]
    sizes = {s["name"]: s["size"] for s in layout["input"]}
    history = next(s["frames"] for s in layout["input"] if s["name"] == "f")
    out = sum(s["size"] for s in layout["output"])
    return ModelConfig(
        history=history,
        foot_values=sizes["f"] // history,
        root_values=sizes["r"] // history,
        pose_size=sizes["c"],
        output_size=out,
        **overrides,
    )


def multiply_adds_per_row(config: ModelConfig) -> int:
    """Multiply-adds one row of x_t costs: every weight once, GRU weights once per history step."""
    c = config
    total = 0

    def gru(inputs: int, hidden: int, layers: int) -> int:
        return sum(((inputs if i == 0 else hidden) + hidden) * 3 * hidden for i in range(layers)) * c.history

    def mlp(inputs: int, hidden: int) -> int:
        return inputs * c.history * hidden + hidden * hidden

    encode = gru if c.gru else (lambda i, h, _layers: mlp(i, h))
    if c.transnet:
        total += encode(c.foot_values + c.root_values, c.gru_hidden, 2) + c.gru_hidden * c.root_output
    total += encode(c.foot_values, c.gru_hidden, 1) + c.gru_hidden * c.experts
    pose_out = c.output_size - (c.root_output if c.transnet else 0)
    expert_in = c.foot_values + 2 + c.pose_size + (c.root_output if c.transnet else c.root_values * c.history)
    total += c.experts * (expert_in * c.expert_hidden + c.expert_hidden * c.expert_hidden + c.expert_hidden * pose_out)
    return total
