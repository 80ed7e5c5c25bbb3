//! One output frame as clients receive it: the root position and one rotation
//! per joint of the bundle's skeleton, in the rotation format the client asked
//! for, with its JSON form (`{"type":"pose",...}`, the server's message and
//! the lines of `recell generate --format jsonl`).

use glam::DVec3;
use serde::ser::{SerializeSeq, SerializeStruct};
use serde::{Deserialize, Serialize, Serializer};

use crate::motion::rotation::{Axis, EulerOrder, rotvec_to_matrix, rotvec_to_quat};

/// How joint rotations are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RotationFormat {
    /// Intrinsic Z, then X, then Y, in degrees: the GENEA BVH channel order.
    #[default]
    EulerZxyDeg,
    /// Unit quaternion, x y z w.
    QuatXyzw,
    /// Axis times angle in radians, as the model computes it.
    Rotvec,
}

impl RotationFormat {
    pub const ALL: [RotationFormat; 3] = [Self::EulerZxyDeg, Self::QuatXyzw, Self::Rotvec];

    /// Numbers per joint.
    pub fn width(self) -> usize {
        match self {
            Self::QuatXyzw => 4,
            Self::EulerZxyDeg | Self::Rotvec => 3,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::EulerZxyDeg => "euler_zxy_deg",
            Self::QuatXyzw => "quat_xyzw",
            Self::Rotvec => "rotvec",
        }
    }

    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|f| f.name() == name)
    }

    fn write(self, rotvec: DVec3, out: &mut Vec<f32>) {
        match self {
            Self::Rotvec => out.extend(rotvec.to_array().map(|v| v as f32)),
            Self::QuatXyzw => out.extend(rotvec_to_quat(rotvec).to_array().map(|v| v as f32)),
            Self::EulerZxyDeg => {
                let zxy = EulerOrder::new([Axis::Z, Axis::X, Axis::Y]).expect("distinct axes");
                let angles = zxy.from_matrix(&rotvec_to_matrix(rotvec));
                out.extend(angles.map(|a| a.to_degrees() as f32));
            }
        }
    }
}

/// One frame of output.
#[derive(Debug, Clone, PartialEq)]
pub struct Pose {
    pub frame: u64,
    /// Seconds on the audio clock: frame / fps.
    pub time: f64,
    pub root: [f32; 3],
    pub format: RotationFormat,
    /// `format.width()` numbers per joint, joints in skeleton order.
    pub rotations: Vec<f32>,
    /// The pose features the rotations were made from (root position, then
    /// a rotation vector per joint), for BVH output and comparisons.
    pub features: Vec<f32>,
}

impl Pose {
    /// Builds the output frame from pose features (root position, then one
    /// rotation vector per joint).
    pub fn from_features(frame: u64, fps: f64, features: Vec<f32>, format: RotationFormat) -> Self {
        let vector = |at: usize| {
            DVec3::new(
                features[at] as f64,
                features[at + 1] as f64,
                features[at + 2] as f64,
            )
        };
        let joints = (features.len() - 3) / 3;
        let mut rotations = Vec::with_capacity(joints * format.width());
        for joint in 0..joints {
            format.write(vector(3 + 3 * joint), &mut rotations);
        }
        Pose {
            frame,
            time: frame as f64 / fps,
            root: [features[0], features[1], features[2]],
            format,
            rotations,
            features,
        }
    }

    /// The `pose` message as one line of JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a pose serialises")
    }
}

impl Serialize for Pose {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut message = serializer.serialize_struct("Pose", 5)?;
        message.serialize_field("type", "pose")?;
        message.serialize_field("frame", &self.frame)?;
        message.serialize_field("time", &self.time)?;
        message.serialize_field("root", &self.root)?;
        message.serialize_field("rotations", &Rotations(self))?;
        message.end()
    }
}

/// The rotations as an array of per-joint arrays.
struct Rotations<'a>(&'a Pose);

impl Serialize for Rotations<'_> {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let pose = self.0;
        let chunks = pose.rotations.chunks_exact(pose.format.width());
        let mut seq = serializer.serialize_seq(Some(chunks.len()))?;
        for joint in chunks {
            seq.serialize_element(joint)?;
        }
        seq.end()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(format: RotationFormat) -> Pose {
        // Root at (1, 2, 3); joint 0 turned 90° about Y; joint 1 at rest.
        let quarter = std::f32::consts::FRAC_PI_2;
        let features = vec![1.0, 2.0, 3.0, 0.0, quarter, 0.0, 0.0, 0.0, 0.0];
        Pose::from_features(3, 30.0, features, format)
    }

    #[test]
    fn each_format_writes_the_same_rotation() {
        let euler = pose(RotationFormat::EulerZxyDeg);
        assert!(
            (euler.rotations[2] - 90.0).abs() < 1e-4,
            "{:?}",
            euler.rotations
        );
        assert!(euler.rotations[..2].iter().all(|v| v.abs() < 1e-4));
        let quat = pose(RotationFormat::QuatXyzw);
        let half = std::f32::consts::FRAC_1_SQRT_2;
        assert!((quat.rotations[1] - half).abs() < 1e-6 && (quat.rotations[3] - half).abs() < 1e-6);
        assert_eq!(&quat.rotations[4..], &[0.0, 0.0, 0.0, 1.0]);
        assert_eq!(
            pose(RotationFormat::Rotvec).rotations,
            pose(RotationFormat::Rotvec).features[3..]
        );
    }

    #[test]
    fn json_has_the_documented_shape() {
        let value: serde_json::Value =
            serde_json::from_str(&pose(RotationFormat::QuatXyzw).to_json()).unwrap();
        assert_eq!(value["type"], "pose");
        assert_eq!(value["frame"], 3);
        assert_eq!(value["time"], 0.1);
        assert_eq!(value["root"], serde_json::json!([1.0, 2.0, 3.0]));
        assert_eq!(value["rotations"].as_array().unwrap().len(), 2);
        assert_eq!(
            value["rotations"][1],
            serde_json::json!([0.0, 0.0, 0.0, 1.0])
        );
    }

    #[test]
    fn format_names_round_trip() {
        for format in RotationFormat::ALL {
            assert_eq!(RotationFormat::parse(format.name()), Some(format));
        }
        assert_eq!(RotationFormat::parse("euler"), None);
    }
}
