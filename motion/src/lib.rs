//! The motion core of TouchWalker: everything both the server and the client need to know about
//! bodies in motion, with no I/O beyond reading and writing motion files.
//!
//! # Layout
//! - [`rotation`]: quaternion <-> matrix <-> 6D conversions.
//! - [`skeleton`]: joint hierarchy, rest offsets, forward kinematics.
//! - [`bvh`]: BVH reader and writer (`.bvh` and `.bvh.gz`).
//! - [`profile`]: per-dataset skeleton profiles (which joints are pelvis, hips, feet; units).
//! - [`clip`]: a motion clip prepared for learning: world positions, avatar frames, contacts.
//! - [`avatar`]: the avatar frame {t} (the one definition of it).
//! - [`contact`]: foot-contact labels.
//! - [`ik`]: two-joint leg IK.
//! - [`mirror`]: left/right mirroring of a motion.
//! - [`features`]: the MotionNet input/output layout x_t, y_t and the code that fills it.
//! - [`contract`]: the typed, versioned dataset manifest and model sidecar (the Rust/Python contract).
//! - [`quality`]: the paper's clip-quality figures (FCPE, FCTE, MPJPE, FS) of generated motion.
//! - [`touch`]: the touch region (region <-> avatar frame, its size in cm), the facing joystick's
//!   curve and a snapshot of the screen's touches: what the client, exporter and tools map by.
//! - [`touch_trace`]: the touch-trace file format (`docs/touch-trace.md`).

pub mod avatar;
pub mod bvh;
pub mod clip;
pub mod contact;
pub mod contract;
pub mod features;
pub mod ik;
pub mod mirror;
pub mod profile;
pub mod quality;
pub mod rotation;
pub mod skeleton;
pub mod touch;
pub mod touch_trace;

pub use avatar::AvatarFrame;
pub use bvh::{BvhError, read_bvh_file, read_bvh_str, write_bvh};
pub use clip::Clip;
pub use features::{FeatureLayout, FrameState};
pub use profile::SkeletonProfile;
pub use skeleton::{Motion, MotionFrame, Skeleton};
