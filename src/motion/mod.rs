//! Motion: the skeleton, BVH files, rotations and forward kinematics, and the
//! pose feature vector that the model learns (root position plus a continuous
//! rotation vector per joint).

pub mod bvh;
pub mod kinematics;
pub mod pose;
pub mod rotation;
pub mod skeleton;

pub use bvh::Motion;
pub use skeleton::{Channel, Joint, Skeleton};

use std::path::Path;

use crate::error::FileError;

/// Loads a skeleton from a `.json` skeleton file or from a BVH file's hierarchy.
pub fn load_skeleton(path: &Path) -> Result<Skeleton, FileError> {
    let is_json = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("json"));
    if is_json {
        Skeleton::load_json(path)
    } else {
        Motion::read(path).map(|m| m.skeleton)
    }
}
