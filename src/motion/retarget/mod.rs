//! Retargeting: poses of the model's skeleton carried onto another rig (a
//! Mixamo character, a Unity or VRM humanoid), frame by frame. Each mapped
//! target bone takes the world rotation its source bone has relative to the
//! source's rest pose, after the two rest poses are aligned bone direction by
//! bone direction, so that a T-pose rig and an A-pose rig both come out right;
//! where a bone points at a mapped child, it is then aimed exactly where the
//! source's corresponding bone points. The hips are placed as the source's
//! are, scaled by the ratio of the hip heights. Rest poses are the skeletons'
//! own: every joint at its rest rotation (zero in BVH, a glTF node's rotation),
//! and the poses' local rotations are absolute, rest included. Pure and
//! synchronous, cheap enough to run for every frame of every session.

mod map;
mod names;

pub use map::JointMap;

use std::path::Path;

use glam::{DMat3, DQuat, DVec3};

use self::map::is_ancestor;
use self::names::{Bone, Finger, Role, Side, role_of};
use super::rotation::{matrix_to_rotvec, rotvec_to_matrix};
use super::{Skeleton, load_skeleton};
use crate::error::{FileError, read_text};

/// Why a target cannot be driven.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RetargetError {
    #[error(
        "nothing in the target maps to the source skeleton: no joint name and no humanoid bone \
         name (Hips, LeftUpperArm, mixamorig:LeftArm, ...) in common; give a joint map"
    )]
    NothingMapped,
    #[error("the source skeleton has no hips joint (a joint named hips, pelvis or root)")]
    NoSourceHips,
    #[error("no target joint is mapped to the source's hips '{0}'")]
    NoTargetHips(String),
    #[error("joint map: {0}")]
    Map(String),
}

/// The source-to-target retargeting of one pair of skeletons.
#[derive(Debug, Clone, PartialEq)]
pub struct Retargeter {
    source: Skeleton,
    target: Skeleton,
    /// Per target joint, how its source drives it (`None`: kept at rest).
    bones: Vec<Option<DrivenBone>>,
    /// Source world axes to target world axes.
    to_target: DMat3,
    /// Per source joint, the inverse of its world rotation at rest.
    source_rest_inverse: Vec<DMat3>,
    /// Per target joint, its world rotation at rest.
    target_rest: Vec<DMat3>,
    hips: HipsPlacement,
}

#[derive(Debug, Clone, PartialEq)]
struct DrivenBone {
    source: usize,
    /// Turns the target's rest bone onto the source's rest bone.
    rest_alignment: DMat3,
    aim: Option<Aim>,
}

/// A bone aimed at a mapped child joint.
#[derive(Debug, Clone, PartialEq)]
struct Aim {
    /// The source joint that the source bone points at.
    source_end: usize,
    /// The target bone's direction at rest, in the target's world.
    rest_direction: DVec3,
}

#[derive(Debug, Clone, PartialEq)]
struct HipsPlacement {
    source: usize,
    target: usize,
    /// The floor point under the hips at rest, in each skeleton's world (the
    /// target's on its ground plane).
    source_floor: DVec3,
    target_floor: DVec3,
    /// Target hip height over source hip height.
    scale: f64,
}

impl Retargeter {
    pub fn new(
        source: &Skeleton,
        target: &Skeleton,
        map: &JointMap,
    ) -> Result<Self, RetargetError> {
        let source_roles: Vec<Option<Role>> = source
            .joints()
            .iter()
            .map(|j| role_of(&j.name).map(|(role, _)| role))
            .collect();
        let source_hips = source_roles
            .iter()
            .position(|r| r.is_some_and(|r| r.bone == Bone::Hips))
            .ok_or(RetargetError::NoSourceHips)?;
        let target_hips = map
            .pairs()
            .find(|&(_, s)| s == source_hips)
            .map(|(t, _)| t)
            .ok_or_else(|| {
                RetargetError::NoTargetHips(source.joints()[source_hips].name.clone())
            })?;
        let rest = RestPoses {
            source: WorldPose::at_rest(source),
            target: WorldPose::at_rest(target),
        };
        let to_target = world_alignment(map, &source_roles, &rest, (source_hips, target_hips));
        let up = nearest_axis(to_target.transpose() * DVec3::Y);
        let hips = HipsPlacement::new(
            source,
            target,
            &rest,
            (source_hips, target_hips),
            up,
            to_target,
        );
        let mut bones: Vec<Option<DrivenBone>> = Vec::with_capacity(target.joints().len());
        for (t, joint) in target.joints().iter().enumerate() {
            let inherited = joint
                .parent
                .and_then(|p| inherited_alignment(&bones, target, p));
            bones.push(map.source_of(t).map(|s| {
                let aim = aim_of(map, target, source, &source_roles, &rest, t);
                let rest_alignment = match &aim {
                    Some(aim) => {
                        let source_direction = to_target
                            * (rest.source.positions[aim.source_end] - rest.source.positions[s]);
                        arc(aim.rest_direction, source_direction)
                    }
                    None => inherited.unwrap_or(DMat3::IDENTITY),
                };
                DrivenBone {
                    source: s,
                    rest_alignment,
                    aim,
                }
            }));
        }
        Ok(Self {
            source: source.clone(),
            target: target.clone(),
            bones,
            to_target,
            source_rest_inverse: rest
                .source
                .rotations
                .iter()
                .map(|r| r.transpose())
                .collect(),
            target_rest: rest.target.rotations,
            hips,
        })
    }

    /// The retargeting onto the skeleton of a BVH, glTF/GLB or JSON skeleton file, with
    /// the joint map of a JSON file or the automatic one; errors name the file.
    pub fn load(source: &Skeleton, target: &Path, map: Option<&Path>) -> Result<Self, FileError> {
        let skeleton = load_skeleton(target)?;
        let map = match map {
            Some(path) => JointMap::from_json(&read_text(path)?, source, &skeleton)
                .map_err(|e| FileError::invalid(path, e.to_string()))?,
            None => JointMap::automatic(source, &skeleton)
                .map_err(|e| FileError::invalid(target, e.to_string()))?,
        };
        Self::new(source, &skeleton, &map).map_err(|e| FileError::invalid(target, e.to_string()))
    }

    pub fn source(&self) -> &Skeleton {
        &self.source
    }

    pub fn target(&self) -> &Skeleton {
        &self.target
    }

    /// Target pose features (root position, then a rotation vector per target
    /// joint) from source pose features of the same form, in double precision
    /// (the identity onto the source's own skeleton holds to 1e-9 rad).
    pub fn apply(&self, source_features: &[f32]) -> Vec<f64> {
        let source = WorldPose::of_features(&self.source, source_features);
        let to_target = self.to_target;
        let joints = self.target.joints();
        let mut world = Vec::with_capacity(joints.len());
        let mut position = Vec::with_capacity(joints.len());
        // Per target joint, its world rotation relative to its rest one.
        let mut turns: Vec<DMat3> = Vec::with_capacity(joints.len());
        let mut out = vec![0.0; 3 + 3 * joints.len()];
        for (t, joint) in joints.iter().enumerate() {
            let (parent_world, parent_position) = joint
                .parent
                .map_or((DMat3::IDENTITY, DVec3::ZERO), |p| (world[p], position[p]));
            // An unmapped joint turns with its parent: its local rotation stays its rest one.
            let turn = match &self.bones[t] {
                Some(bone) => bone.turn(&source, &self.source_rest_inverse, to_target),
                None => joint.parent.map_or(DMat3::IDENTITY, |p| turns[p]),
            };
            let rotation = turn * self.target_rest[t];
            let local = matrix_to_rotvec(&(parent_world.transpose() * rotation));
            write_vector(&mut out[3 + 3 * t..6 + 3 * t], local);
            position.push(parent_position + parent_world * joint.offset);
            world.push(rotation);
            turns.push(turn);
        }
        let hips = &self.hips;
        let wanted = hips.target_floor
            + hips.scale * (to_target * (source.positions[hips.source] - hips.source_floor));
        let root = wanted - (position[hips.target] - position[0]);
        write_vector(&mut out[..3], root);
        out
    }
}

impl DrivenBone {
    /// The target bone's world rotation relative to its rest one: the source
    /// bone's relative to its rest, in the target's axes, after the rest
    /// alignment.
    fn turn(&self, source: &WorldPose, source_rest_inverse: &[DMat3], to_target: DMat3) -> DMat3 {
        let source_turn = source.rotations[self.source] * source_rest_inverse[self.source];
        let transferred = to_target * source_turn * to_target.transpose() * self.rest_alignment;
        let Some(aim) = &self.aim else {
            return transferred;
        };
        let wanted = to_target * (source.positions[aim.source_end] - source.positions[self.source]);
        arc(transferred * aim.rest_direction, wanted) * transferred
    }
}

/// The shortest rotation turning direction `from` onto direction `to`
/// (identity where either has no length).
fn arc(from: DVec3, to: DVec3) -> DMat3 {
    match (from.try_normalize(), to.try_normalize()) {
        (Some(from), Some(to)) => DMat3::from_quat(DQuat::from_rotation_arc(from, to)),
        _ => DMat3::IDENTITY,
    }
}

/// The rest alignment an unmapped or unaimed joint inherits: its nearest
/// mapped ancestor's, so that the fingers of an A-pose hand turn with it.
fn inherited_alignment(
    bones: &[Option<DrivenBone>],
    target: &Skeleton,
    joint: usize,
) -> Option<DMat3> {
    let mut at = Some(joint);
    while let Some(j) = at {
        if let Some(bone) = &bones[j] {
            return Some(bone.rest_alignment);
        }
        at = target.joints()[j].parent;
    }
    None
}

struct RestPoses {
    source: WorldPose,
    target: WorldPose,
}

/// The bone of target joint `t` points at one of its mapped children (the
/// nearest mapped joints below it): the only one, or where there are several,
/// the one that continues the body's main chain (the spine from the hips, the
/// neck from the chest, the middle finger from the hand). Bones of no length
/// on either side are not aimed.
fn aim_of(
    map: &JointMap,
    target: &Skeleton,
    source: &Skeleton,
    source_roles: &[Option<Role>],
    rest: &RestPoses,
    t: usize,
) -> Option<Aim> {
    let s = map.source_of(t)?;
    let has_length = |c: usize| {
        let end = map.source_of(c).expect("a mapped child");
        let long = |a: DVec3, b: DVec3| (a - b).length() > 1e-6;
        long(rest.target.positions[c], rest.target.positions[t])
            && long(rest.source.positions[end], rest.source.positions[s])
    };
    let children: Vec<usize> = (t + 1..target.joints().len())
        .filter(|&c| map.source_of(c).is_some() && map.mapped_ancestor(target, c) == Some(t))
        .filter(|&c| has_length(c))
        .collect();
    let chosen = match children.as_slice() {
        [only] => *only,
        [] => return None,
        several => {
            let rank = |c: &usize| source_roles[map.source_of(*c)?].and_then(main_chain_rank);
            let best = several.iter().filter_map(rank).min()?;
            let mut ranked = several.iter().filter(|c| rank(c) == Some(best));
            let first = *ranked.next()?;
            if ranked.next().is_some() {
                return None;
            }
            first
        }
    };
    let source_end = map.source_of(chosen)?;
    debug_assert!(is_ancestor(source, s, source_end));
    Some(Aim {
        source_end,
        rest_direction: rest.target.positions[chosen] - rest.target.positions[t],
    })
}

/// How strongly a child continues its parent's main chain (lower first).
fn main_chain_rank(role: Role) -> Option<u8> {
    match role.bone {
        Bone::Spine => Some(0),
        Bone::Neck => Some(1),
        Bone::Head => Some(2),
        Bone::Finger(Finger::Middle, _) => Some(3),
        Bone::Finger(Finger::Index, _) => Some(4),
        _ => None,
    }
}

/// The rotation from the source's world axes to the target's, from the
/// up direction (hips to the highest mapped trunk joint) and the left-right
/// direction (a mapped pair of arms or legs) at rest, rounded to the nearest
/// rotation that maps axes onto axes, since rigs differ by conventions (Y or Z
/// up, facing +Z or −Z), not by odd angles; the rest poses' own small leans
/// are left to the bones.
fn world_alignment(
    map: &JointMap,
    source_roles: &[Option<Role>],
    rest: &RestPoses,
    (source_hips, target_hips): (usize, usize),
) -> DMat3 {
    let pair_direction = |from: (usize, usize), to: (usize, usize)| {
        (
            rest.source.positions[to.1] - rest.source.positions[from.1],
            rest.target.positions[to.0] - rest.target.positions[from.0],
        )
    };
    let role_of_pair = |(_, s): (usize, usize)| source_roles[s];
    let trunk = map
        .pairs()
        .filter(|&p| {
            role_of_pair(p).is_some_and(|r| matches!(r.bone, Bone::Spine | Bone::Neck | Bone::Head))
        })
        .max_by(|a, b| {
            let height = |p: &(usize, usize)| {
                (rest.source.positions[p.1] - rest.source.positions[source_hips]).length()
            };
            height(a).total_cmp(&height(b))
        });
    let Some(trunk) = trunk else {
        return DMat3::IDENTITY;
    };
    let (source_up, target_up) = pair_direction((target_hips, source_hips), trunk);
    let lateral = [Bone::UpperArm, Bone::UpperLeg, Bone::Shoulder, Bone::Hand]
        .into_iter()
        .find_map(|bone| {
            let find = |side| {
                map.pairs()
                    .find(|&p| role_of_pair(p) == Some(Role { bone, side }))
            };
            Some(pair_direction(find(Side::Right)?, find(Side::Left)?))
        });
    let raw = match lateral {
        Some((source_left, target_left)) => {
            frame(target_up, target_left) * frame(source_up, source_left).transpose()
        }
        None => arc(source_up, target_up),
    };
    axis_rotation(raw).unwrap_or(raw)
}

/// An orthonormal frame whose first axis is `up` and whose second lies in
/// the plane of `up` and `left`.
fn frame(up: DVec3, left: DVec3) -> DMat3 {
    let up = up.normalize_or(DVec3::Y);
    let left = (left - left.dot(up) * up).normalize_or(up.any_orthonormal_vector());
    DMat3::from_cols(up, left, up.cross(left))
}

/// `m` rounded to a rotation that maps each axis onto an axis, if the
/// rounding gives one.
fn axis_rotation(m: DMat3) -> Option<DMat3> {
    let columns = [m.x_axis, m.y_axis, m.z_axis].map(nearest_axis);
    let rounded = DMat3::from_cols(columns[0], columns[1], columns[2]);
    ((rounded.determinant() - 1.0).abs() < 1e-9).then_some(rounded)
}

/// The signed unit axis nearest to `v`.
fn nearest_axis(v: DVec3) -> DVec3 {
    let a = v.abs();
    let axis = if a.x >= a.y && a.x >= a.z {
        DVec3::X
    } else if a.y >= a.z {
        DVec3::Y
    } else {
        DVec3::Z
    };
    axis * v.dot(axis).signum()
}

impl HipsPlacement {
    /// `up` is the source's up axis. The source's floor is its lowest joint
    /// or end site at rest, along it; the target's is its ground plane (zero
    /// along up); the heights that scale the motion are both the hips' over
    /// the lowest joint at rest.
    fn new(
        source: &Skeleton,
        target: &Skeleton,
        rest: &RestPoses,
        (source_hips, target_hips): (usize, usize),
        up: DVec3,
        to_target: DMat3,
    ) -> Self {
        let (source_floor, source_height) = floor_under(source, &rest.source, source_hips, up);
        let target_up = to_target * up;
        let (target_under_hips, target_height) =
            floor_under(target, &rest.target, target_hips, target_up);
        // The target stands on its world's ground plane whatever its rest
        // height: Mixamo rigs rest with the hips at the origin and expect the
        // motion to lift them to standing height, as the source's does.
        let target_floor = target_under_hips - target_under_hips.dot(target_up) * target_up;
        let scale = if source_height > 1e-6 && target_height > 1e-6 {
            target_height / source_height
        } else {
            1.0
        };
        Self {
            source: source_hips,
            target: target_hips,
            source_floor,
            target_floor,
            scale,
        }
    }
}

/// The point on the floor under joint `hips` at rest, and the hips' height.
fn floor_under(skeleton: &Skeleton, rest: &WorldPose, hips: usize, up: DVec3) -> (DVec3, f64) {
    let positions = &rest.positions;
    let end_sites = skeleton
        .joints()
        .iter()
        .zip(positions.iter().zip(&rest.rotations))
        .filter_map(|(joint, (at, rotation))| joint.end_site.map(|end| *at + *rotation * end));
    let lowest = positions
        .iter()
        .copied()
        .chain(end_sites)
        .map(|p| p.dot(up))
        .fold(f64::INFINITY, f64::min);
    let height = positions[hips].dot(up) - lowest;
    (positions[hips] - height * up, height)
}

/// World rotations and positions of every joint of a pose.
struct WorldPose {
    rotations: Vec<DMat3>,
    positions: Vec<DVec3>,
}

impl WorldPose {
    /// The pose of pose features (root position, a rotation vector per joint).
    fn of_features(skeleton: &Skeleton, features: &[f32]) -> Self {
        let vector = |at: usize| {
            DVec3::new(
                features[at].into(),
                features[at + 1].into(),
                features[at + 2].into(),
            )
        };
        Self::new(skeleton, vector(0), |index| {
            rotvec_to_matrix(vector(3 + 3 * index))
        })
    }

    /// The rest pose: every joint at its rest rotation, the root at its offset.
    fn at_rest(skeleton: &Skeleton) -> Self {
        let joints = skeleton.joints();
        Self::new(skeleton, joints[0].offset, |index| {
            DMat3::from_quat(joints[index].rest_rotation)
        })
    }

    fn new(skeleton: &Skeleton, root: DVec3, local: impl Fn(usize) -> DMat3) -> Self {
        let joints = skeleton.joints();
        let mut pose = Self {
            rotations: Vec::with_capacity(joints.len()),
            positions: Vec::with_capacity(joints.len()),
        };
        for (index, joint) in joints.iter().enumerate() {
            let (rotation, position) = match joint.parent {
                Some(p) => (
                    pose.rotations[p] * local(index),
                    pose.positions[p] + pose.rotations[p] * joint.offset,
                ),
                None => (local(index), root),
            };
            pose.rotations.push(rotation);
            pose.positions.push(position);
        }
        pose
    }
}

fn write_vector(out: &mut [f64], v: DVec3) {
    out.copy_from_slice(&v.to_array());
}

#[cfg(test)]
mod tests;
