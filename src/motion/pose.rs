//! The pose feature vector of `recell dataset`: the root position followed by
//! one rotation vector (axis × angle, radians) per joint, kept continuous from
//! frame to frame, before any channel removal. The inverse turns such vectors
//! back into BVH channel values on a skeleton.

use glam::DVec3;

use super::bvh::Motion;
use super::rotation::{continuous_rotvec, matrix_to_rotvec, rotvec_to_matrix};
use super::skeleton::{Channel, Skeleton};
use crate::array::Matrix;

const AXES: [&str; 3] = ["x", "y", "z"];

/// Column names: `<root>.position.x` ... then `<joint>.rotvec.x` ... per joint.
pub fn pose_feature_names(skeleton: &Skeleton) -> Vec<String> {
    let joints = skeleton.joints();
    let root = AXES
        .iter()
        .map(|a| format!("{}.position.{a}", joints[0].name));
    let rotations = joints
        .iter()
        .flat_map(|j| AXES.iter().map(move |a| format!("{}.rotvec.{a}", j.name)));
    root.chain(rotations).collect()
}

pub fn pose_feature_count(skeleton: &Skeleton) -> usize {
    3 + 3 * skeleton.joints().len()
}

/// One row of pose features per frame of `motion`.
pub fn pose_features(motion: &Motion) -> Matrix {
    let skeleton = &motion.skeleton;
    let joints = skeleton.joints();
    let width = pose_feature_count(skeleton);
    let mut out = Matrix::zeros(motion.frame_count(), width);
    let mut previous = vec![DVec3::ZERO; joints.len()];
    for frame_index in 0..motion.frame_count() {
        let frame = motion.frame(frame_index);
        let row = out.row_mut(frame_index);
        let root_position = joints[0].local_translation(&frame[skeleton.channel_range(0)]);
        write_vector(&mut row[..3], root_position);
        for (index, joint) in joints.iter().enumerate() {
            let rotation = joint.local_rotation(&frame[skeleton.channel_range(index)]);
            let rotvec = continuous_rotvec(matrix_to_rotvec(&rotation), previous[index]);
            previous[index] = rotvec;
            write_vector(&mut row[3 + 3 * index..6 + 3 * index], rotvec);
        }
    }
    out
}

fn write_vector(out: &mut [f32], v: DVec3) {
    for (o, x) in out.iter_mut().zip(v.to_array()) {
        *o = x as f32;
    }
}

/// BVH channel values of one frame from one row of pose features: rotations
/// become Euler angles in each joint's channel order, the root's position
/// channels take the root position, every other position channel its offset.
pub fn frame_from_pose_features(skeleton: &Skeleton, features: &[f32]) -> Vec<f64> {
    let vector = |at: usize| {
        DVec3::new(
            features[at] as f64,
            features[at + 1] as f64,
            features[at + 2] as f64,
        )
    };
    let mut frame = Vec::with_capacity(skeleton.channel_count());
    for (index, joint) in skeleton.joints().iter().enumerate() {
        let translation = if index == 0 { vector(0) } else { joint.offset };
        let order = joint.rotation_order();
        let angles = order.from_matrix(&rotvec_to_matrix(vector(3 + 3 * index)));
        for channel in &joint.channels {
            frame.push(match channel {
                Channel::Position(axis) => translation[axis.index()],
                Channel::Rotation(axis) => {
                    let slot = order
                        .axes()
                        .iter()
                        .position(|a| a == axis)
                        .expect("axis in order");
                    angles[slot].to_degrees()
                }
            });
        }
    }
    frame
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn features_round_trip_to_the_same_joint_positions() {
        let m = Motion::read(Path::new("../shared/data/bvh/test_mocapbank.bvh")).unwrap();
        let features = pose_features(&m);
        assert_eq!(features.cols(), pose_feature_count(&m.skeleton));
        for index in [0, 100, 454] {
            let frame = frame_from_pose_features(&m.skeleton, features.row(index));
            let original = super::super::kinematics::joint_positions(&m.skeleton, m.frame(index));
            let rebuilt = super::super::kinematics::joint_positions(&m.skeleton, &frame);
            for (a, b) in original.iter().zip(&rebuilt) {
                // float32 features: centimetres agree to well under a millimetre.
                assert!((*a - *b).length() < 1e-3, "frame {index}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn rotation_vectors_stay_continuous() {
        let m = Motion::read(Path::new("../shared/data/bvh/test_mocapbank.bvh")).unwrap();
        let features = pose_features(&m);
        for col in 3..features.cols() {
            let column: Vec<f32> = features.column(col).collect();
            let biggest_step = column
                .windows(2)
                .map(|w| (w[1] - w[0]).abs())
                .fold(0.0, f32::max);
            // A flip at angle π would jump by about 2π.
            assert!(biggest_step < 3.0, "column {col} jumps by {biggest_step}");
        }
    }

    #[test]
    fn names_match_columns() {
        let m = Motion::read(Path::new("../shared/reference/genea2022-rest.bvh")).unwrap();
        let names = pose_feature_names(&m.skeleton);
        assert_eq!(names.len(), 3 + 83 * 3);
        assert_eq!(names[0], "body_world.position.x");
        assert_eq!(names[6], "b_root.rotvec.x");
    }
}
