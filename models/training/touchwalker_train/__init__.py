"""TouchWalker-MotionNet trainer: learns from the Rust dataset builder's tensors and manifest.

Layout, bottom-up (a module imports only those before it; tests/test_structure.py checks it):
`contract` (the manifest and sidecar shapes shared with Rust, the training record), `data`
(manifest, tensors, validation split), `fk` (differentiable forward kinematics), `losses` (the
paper's five losses and their mean over rows), `model` (TransNet + MoE-GRU PoseNet and ablation
variants), `export` (ONNX with normalisation inside, parity, re-export with a sidecar), `train`
(the training loop, CLI), `quantize` (an int8 copy of an exported model for serving).
"""
