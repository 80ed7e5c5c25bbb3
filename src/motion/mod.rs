//! Motion: the skeleton, BVH files, rotations and forward kinematics, the
//! pose feature vector that the model learns (root position plus a continuous
//! rotation vector per joint), and retargeting those poses onto other rigs.

pub mod bvh;
pub mod codec;
pub mod gltf_rig;
pub mod kinematics;
pub mod pose;
pub mod retarget;
pub mod rotation;
pub mod skeleton;

pub use bvh::Motion;
pub use codec::PoseCodec;
pub use skeleton::{Channel, Joint, Skeleton};

use std::path::Path;

use crate::error::FileError;

/// Loads a skeleton from a `.json` skeleton file, a glTF skin (`.gltf`,
/// `.glb`) or a BVH file's hierarchy (any other name).
pub fn load_skeleton(path: &Path) -> Result<Skeleton, FileError> {
    let extension = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase());
    match extension.as_deref() {
        Some("json") => Skeleton::load_json(path),
        Some("gltf" | "glb") => gltf_rig::load(path),
        _ => Motion::read(path).map(|m| m.skeleton),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn skeleton_loads_from_json_or_bvh_alike() {
        let from_json =
            load_skeleton(Path::new("../shared/reference/genea2022-skeleton.json")).unwrap();
        let from_bvh = load_skeleton(Path::new("../shared/reference/genea2022-rest.bvh")).unwrap();
        assert!(from_json.same_hierarchy(&from_bvh));
        let err = load_skeleton(Path::new("no-such-skeleton.json")).unwrap_err();
        assert!(err.to_string().contains("no-such-skeleton.json"), "{err}");
    }
}
