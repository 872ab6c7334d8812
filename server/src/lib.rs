//! The TouchWalker motion server and its tools.
//!
//! # Layout
//! - [`dataset`]: `dataset build` — BVH clips to MotionNet training tensors plus a manifest.
//! - [`safetensors`]: a minimal writer for the safetensors tensor format.

pub mod dataset;
pub mod safetensors;
