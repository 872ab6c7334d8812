"""TouchWalker-MotionNet trainer: learns from the Rust dataset builder's tensors and manifest.

Layout: `data` (manifest, tensors, validation split), `fk` (differentiable forward kinematics),
`model` (TransNet + MoE-GRU PoseNet and ablation variants), `losses` (the paper's five losses),
`train` (the training loop, CLI), `export` (ONNX with normalisation inside plus the JSON sidecar).
"""
