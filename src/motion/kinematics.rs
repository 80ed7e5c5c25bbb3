//! Forward kinematics: the world positions of the joints of one frame. The
//! objective metrics (jerk, hand speed, beat consistency) and the pictures of
//! generated motion all work on these positions.

use glam::{DMat3, DVec3};

use super::skeleton::Skeleton;

/// World position of every joint (the skeleton's order) for one MOTION frame.
pub fn joint_positions(skeleton: &Skeleton, frame: &[f64]) -> Vec<DVec3> {
    let joints = skeleton.joints();
    let mut rotations: Vec<DMat3> = Vec::with_capacity(joints.len());
    let mut positions: Vec<DVec3> = Vec::with_capacity(joints.len());
    for (index, joint) in joints.iter().enumerate() {
        let values = &frame[skeleton.channel_range(index)];
        let translation = joint.local_translation(values);
        let rotation = joint.local_rotation(values);
        let (parent_rotation, parent_position) = match joint.parent {
            Some(p) => (rotations[p], positions[p]),
            None => (DMat3::IDENTITY, DVec3::ZERO),
        };
        positions.push(parent_position + parent_rotation * translation);
        rotations.push(parent_rotation * rotation);
    }
    positions
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::bvh::parse;

    const TWO_BONES: &str = "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\nJOINT b\n{\nOFFSET 10 0 0\nCHANNELS 3 Zrotation Xrotation Yrotation\nJOINT c\n{\nOFFSET 0 5 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n}\n}\n}\nMOTION\nFrames: 1\nFrame Time: 0.1\n1 2 3 0 0 90 90 0 0 0 0 0\n";

    #[test]
    fn rotations_carry_children() {
        let m = parse(TWO_BONES).unwrap();
        let p = joint_positions(&m.skeleton, m.frame(0));
        // Root at (1,2,3) turned 90° about Y: +X becomes -Z.
        assert!((p[0] - DVec3::new(1.0, 2.0, 3.0)).length() < 1e-12);
        assert!(
            (p[1] - DVec3::new(1.0, 2.0, -7.0)).length() < 1e-12,
            "{}",
            p[1]
        );
        // b turns 90° about Z, so c's +Y offset points along -X in b's
        // parent frame, which the root maps to +Z.
        assert!(
            (p[2] - DVec3::new(1.0, 2.0, -2.0)).length() < 1e-12,
            "{}",
            p[2]
        );
    }

    #[test]
    fn rest_pose_positions_sum_offsets_when_unrotated() {
        let m = parse(&TWO_BONES.replace("1 2 3 0 0 90 90 0 0 0 0 0", "0 0 0 0 0 0 0 0 0 0 0 0"))
            .unwrap();
        let p = joint_positions(&m.skeleton, m.frame(0));
        assert_eq!(p[2], DVec3::new(10.0, 5.0, 0.0));
    }
}
