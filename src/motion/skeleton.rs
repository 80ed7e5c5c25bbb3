//! The skeleton: joints in BVH column order, each with its parent, bone
//! offset, channels, rest rotation and optional end site. It loads from a BVH
//! hierarchy, from a glTF skin (`gltf_rig`) or from the JSON form of
//! ../shared/reference/genea2022-skeleton.json, and is written back in that
//! JSON form (dataset manifests, model bundles, `ready.skeleton`).

use std::collections::HashMap;
use std::ops::Range;
use std::path::Path;

use glam::{DMat3, DQuat, DVec3};
use serde::{Deserialize, Serialize};

use super::rotation::{Axis, EulerOrder};
use crate::error::{FileError, SyntaxError, read_text};

/// One BVH channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Channel {
    Position(Axis),
    Rotation(Axis),
}

impl Channel {
    /// Parses a BVH channel name such as `Zrotation` (case-insensitive).
    pub fn parse(name: &str) -> Option<Channel> {
        let lower = name.to_ascii_lowercase();
        let (axis, kind) = lower.split_at_checked(1)?;
        let axis = match axis {
            "x" => Axis::X,
            "y" => Axis::Y,
            "z" => Axis::Z,
            _ => return None,
        };
        match kind {
            "position" => Some(Channel::Position(axis)),
            "rotation" => Some(Channel::Rotation(axis)),
            _ => None,
        }
    }

    pub fn name(self) -> String {
        match self {
            Channel::Position(axis) => format!("{}position", axis.letter()),
            Channel::Rotation(axis) => format!("{}rotation", axis.letter()),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Joint {
    pub name: String,
    pub parent: Option<usize>,
    pub offset: DVec3,
    pub channels: Vec<Channel>,
    pub end_site: Option<DVec3>,
    /// The joint's local rotation in the rig's rest pose: the identity in BVH
    /// (whose rest pose is every channel at zero), a glTF node's own rotation.
    /// A pose's local rotations are absolute, rest included.
    pub rest_rotation: DQuat,
}

impl Joint {
    /// The Euler order of this joint's rotation channels; axes without a
    /// channel (always at angle 0) follow in X, Y, Z order.
    pub fn rotation_order(&self) -> EulerOrder {
        let mut axes: Vec<Axis> = Vec::with_capacity(3);
        for axis in self.rotation_axes().chain([Axis::X, Axis::Y, Axis::Z]) {
            if !axes.contains(&axis) {
                axes.push(axis);
            }
        }
        EulerOrder::new([axes[0], axes[1], axes[2]]).expect("three distinct axes")
    }

    fn rotation_axes(&self) -> impl Iterator<Item = Axis> + '_ {
        self.channels.iter().filter_map(|c| match c {
            Channel::Rotation(axis) => Some(*axis),
            Channel::Position(_) => None,
        })
    }

    /// The local rotation given this joint's channel values (degrees for
    /// rotations): the product of the rotation channels in channel order.
    pub fn local_rotation(&self, values: &[f64]) -> DMat3 {
        self.channels.iter().zip(values).fold(
            DMat3::IDENTITY,
            |m, (channel, value)| match channel {
                Channel::Rotation(axis) => m * axis.rotation(value.to_radians()),
                Channel::Position(_) => m,
            },
        )
    }

    /// The translation from the parent: the offset, with any axis that has a
    /// position channel taken from that channel.
    pub fn local_translation(&self, values: &[f64]) -> DVec3 {
        let mut translation = self.offset;
        for (channel, value) in self.channels.iter().zip(values) {
            if let Channel::Position(axis) = channel {
                translation[axis.index()] = *value;
            }
        }
        translation
    }
}

/// A validated hierarchy: the root comes first, every parent precedes its
/// children, names are unique.
#[derive(Debug, Clone, PartialEq)]
pub struct Skeleton {
    joints: Vec<Joint>,
    channel_starts: Vec<usize>,
}

impl Skeleton {
    pub fn new(joints: Vec<Joint>) -> Result<Self, String> {
        if joints.is_empty() {
            return Err("the skeleton has no joints".into());
        }
        for (index, joint) in joints.iter().enumerate() {
            match joint.parent {
                None if index != 0 => {
                    return Err(format!(
                        "joint '{}' has no parent but is not the first joint",
                        joint.name
                    ));
                }
                Some(parent) if parent >= index => {
                    return Err(format!("joint '{}' comes before its parent", joint.name));
                }
                _ => {}
            }
            if joints[..index].iter().any(|j| j.name == joint.name) {
                return Err(format!("joint name '{}' appears twice", joint.name));
            }
        }
        let channel_starts = joints
            .iter()
            .scan(0, |start, joint| {
                let this = *start;
                *start += joint.channels.len();
                Some(this)
            })
            .collect();
        Ok(Self {
            joints,
            channel_starts,
        })
    }

    pub fn joints(&self) -> &[Joint] {
        &self.joints
    }

    pub fn channel_count(&self) -> usize {
        self.channel_starts.last().copied().unwrap_or(0)
            + self.joints.last().map_or(0, |j| j.channels.len())
    }

    /// The columns of a MOTION frame that belong to joint `index`.
    pub fn channel_range(&self, index: usize) -> Range<usize> {
        let start = self.channel_starts[index];
        start..start + self.joints[index].channels.len()
    }

    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }

    /// Same joints, parents and channels (offsets may differ, as they do
    /// between GENEA speakers).
    pub fn same_hierarchy(&self, other: &Skeleton) -> bool {
        self.joints.len() == other.joints.len()
            && self
                .joints
                .iter()
                .zip(&other.joints)
                .all(|(a, b)| a.name == b.name && a.parent == b.parent && a.channels == b.channels)
    }

    /// Parses the JSON skeleton format.
    pub fn from_json(text: &str) -> Result<Self, SyntaxError> {
        let file: SkeletonJson =
            serde_json::from_str(text).map_err(|e| SyntaxError::new(e.line(), e.to_string()))?;
        file.into_skeleton()
            .map_err(|message| SyntaxError::new(1, message))
    }

    pub fn load_json(path: &Path) -> Result<Self, FileError> {
        Self::from_json(&read_text(path)?).map_err(|e| FileError::syntax(path, e))
    }

    /// The JSON form, as `from_json` reads it.
    pub fn to_json(&self) -> serde_json::Value {
        let joints = self
            .joints
            .iter()
            .map(|j| JointJson {
                name: j.name.clone(),
                parent: j.parent.map(|p| self.joints[p].name.clone()),
                offset: j.offset.to_array(),
                channels: j.channels.iter().map(|c| c.name()).collect(),
                end_site: j.end_site.map(|e| e.to_array()),
                rest_rotation: (j.rest_rotation != DQuat::IDENTITY)
                    .then(|| j.rest_rotation.to_array()),
            })
            .collect();
        serde_json::to_value(SkeletonJson { joints }).expect("a skeleton serialises")
    }
}

#[derive(Serialize, Deserialize)]
struct SkeletonJson {
    joints: Vec<JointJson>,
}

#[derive(Serialize, Deserialize)]
struct JointJson {
    name: String,
    parent: Option<String>,
    offset: [f64; 3],
    channels: Vec<String>,
    end_site: Option<[f64; 3]>,
    /// x, y, z, w; absent for the identity.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    rest_rotation: Option<[f64; 4]>,
}

impl SkeletonJson {
    fn into_skeleton(self) -> Result<Skeleton, String> {
        let parents: HashMap<&str, Option<&str>> = self
            .joints
            .iter()
            .map(|j| (j.name.as_str(), j.parent.as_deref()))
            .collect();
        let mut joints: Vec<Joint> = Vec::with_capacity(self.joints.len());
        for j in &self.joints {
            let parent = match &j.parent {
                None => None,
                Some(name) => match joints.iter().position(|p| &p.name == name) {
                    Some(index) => Some(index),
                    None => return Err(misplaced_parent(&parents, &j.name, name)),
                },
            };
            let channels = j
                .channels
                .iter()
                .map(|c| {
                    Channel::parse(c)
                        .ok_or_else(|| format!("joint '{}': unknown channel '{c}'", j.name))
                })
                .collect::<Result<_, _>>()?;
            let rest_rotation = match j.rest_rotation {
                None => DQuat::IDENTITY,
                Some(q) => unit_quaternion(q).ok_or_else(|| {
                    format!(
                        "joint '{}': rest_rotation {q:?} is not a rotation (a quaternion x, y, z, w of non-zero length)",
                        j.name
                    )
                })?,
            };
            joints.push(Joint {
                name: j.name.clone(),
                parent,
                offset: DVec3::from_array(j.offset),
                channels,
                end_site: j.end_site.map(DVec3::from_array),
                rest_rotation,
            });
        }
        Skeleton::new(joints)
    }
}

/// The unit quaternion of x, y, z, w, if they are finite and not all zero;
/// one already of unit length is kept as it is, so that it round-trips.
fn unit_quaternion([x, y, z, w]: [f64; 4]) -> Option<DQuat> {
    let q = DQuat::from_xyzw(x, y, z, w);
    if !q.is_finite() || q.length() <= 1e-6 {
        return None;
    }
    let unit = (q.length_squared() - 1.0).abs() < 1e-12;
    Some(if unit { q } else { q.normalize() })
}

/// Why joint `joint`'s parent `parent` is not among the joints before it:
/// there is no such joint, the parents loop back, or it is listed later.
fn misplaced_parent(parents: &HashMap<&str, Option<&str>>, joint: &str, parent: &str) -> String {
    if !parents.contains_key(parent) {
        return format!("joint '{joint}': parent '{parent}' is not a joint of the skeleton");
    }
    let mut chain = vec![joint];
    let mut at = Some(parent);
    while let Some(name) = at {
        if chain.contains(&name) {
            chain.push(name);
            return format!("joints {} form a cycle", chain.join(" -> "));
        }
        chain.push(name);
        at = parents.get(name).copied().flatten();
    }
    format!("joint '{joint}' is listed before its parent '{parent}' (parents come first)")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn genea() -> Skeleton {
        Skeleton::load_json(Path::new("../shared/reference/genea2022-skeleton.json")).unwrap()
    }

    #[test]
    fn genea_json_has_83_joints_of_six_channels() {
        let s = genea();
        assert_eq!(s.joints().len(), 83);
        assert_eq!(s.channel_count(), 498);
        assert_eq!(s.channel_range(1), 6..12);
        assert!(
            s.joints()
                .iter()
                .all(|j| j.rotation_order() == EulerOrder::ZXY)
        );
        assert_eq!(s.joints()[1].name, "b_root");
        assert_eq!(s.joints()[1].parent, Some(0));
    }

    #[test]
    fn json_round_trip_is_identity() {
        let s = genea();
        assert_eq!(Skeleton::from_json(&s.to_json().to_string()).unwrap(), s);
    }

    #[test]
    fn json_errors_name_the_problem() {
        let err = Skeleton::from_json(r#"{"joints":[{"name":"a","parent":"b","offset":[0,0,0],"channels":[],"end_site":null}]}"#)
            .unwrap_err();
        assert!(err.message.contains("parent 'b' is not a joint"), "{err}");
        let joint = |name: &str, parent: &str| {
            format!(
                r#"{{"name":"{name}","parent":"{parent}","offset":[0,0,0],"channels":[],"end_site":null}}"#
            )
        };
        let cycle = format!(
            r#"{{"joints":[{},{},{}]}}"#,
            joint("a", "b"),
            joint("b", "c"),
            joint("c", "a")
        );
        let err = Skeleton::from_json(&cycle).unwrap_err();
        assert_eq!(err.message, "joints a -> b -> c -> a form a cycle");
        let root = r#"{"name":"r","parent":null,"offset":[0,0,0],"channels":[],"end_site":null}"#;
        let late = format!(
            r#"{{"joints":[{root},{},{}]}}"#,
            joint("a", "b"),
            joint("b", "r")
        );
        let err = Skeleton::from_json(&late).unwrap_err();
        assert!(
            err.message.contains("'a' is listed before its parent 'b'"),
            "{err}"
        );
        let err = Skeleton::from_json(r#"{"joints":[{"name":"a","parent":null,"offset":[0,0,0],"channels":["Wrotation"],"end_site":null}]}"#)
            .unwrap_err();
        assert!(err.message.contains("Wrotation"), "{err}");
        let err = Skeleton::from_json("{\n\"joints\": [1,\n").unwrap_err();
        assert_eq!(err.line, 2);
    }

    #[test]
    fn rest_rotations_round_trip_and_bad_ones_are_named() {
        let text = r#"{"joints":[{"name":"r","parent":null,"offset":[0,0,0],"channels":[],"end_site":null,"rest_rotation":[0,0,2,0]}]}"#;
        let s = Skeleton::from_json(text).unwrap();
        assert_eq!(
            s.joints()[0].rest_rotation,
            DQuat::from_xyzw(0.0, 0.0, 1.0, 0.0)
        );
        assert_eq!(Skeleton::from_json(&s.to_json().to_string()).unwrap(), s);
        assert!(
            genea().to_json()["joints"][0]
                .get("rest_rotation")
                .is_none()
        );
        let err = Skeleton::from_json(&text.replace("[0,0,2,0]", "[0,0,0,0]")).unwrap_err();
        assert!(
            err.message
                .contains("joint 'r': rest_rotation [0.0, 0.0, 0.0, 0.0]"),
            "{err}"
        );
    }

    #[test]
    fn partial_rotation_channels_get_a_full_order() {
        let joint = Joint {
            name: "j".into(),
            parent: None,
            offset: DVec3::ZERO,
            channels: vec![Channel::Rotation(Axis::Y)],
            end_site: None,
            rest_rotation: DQuat::IDENTITY,
        };
        assert_eq!(joint.rotation_order().to_string(), "YXZ");
    }
}
