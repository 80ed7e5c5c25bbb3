use std::path::Path;

use super::*;
use crate::motion::{Joint, load_skeleton};

fn genea() -> Skeleton {
    load_skeleton(Path::new("../shared/reference/genea2022-skeleton.json")).unwrap()
}

fn mixamo() -> Skeleton {
    load_skeleton(Path::new("../shared/data/bvh/test_freebvh.bvh")).unwrap()
}

/// A reproducible pose: every joint turned by up to about 0.8 rad about a
/// varying axis, the root moved off the origin.
fn pose(skeleton: &Skeleton, seed: u32) -> Vec<f32> {
    let mut state = seed.wrapping_mul(2_654_435_761).max(1);
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 17;
        state ^= state << 5;
        state as f32 / u32::MAX as f32 - 0.5
    };
    let mut features = vec![12.0 * next(), 3.0 * next(), -20.0 * next()];
    for _ in skeleton.joints() {
        features.extend([1.6 * next(), 1.6 * next(), 1.6 * next()]);
    }
    features
}

fn rotation_at(features: &[f64], joint: usize) -> DMat3 {
    let v = DVec3::from_slice(&features[3 + 3 * joint..6 + 3 * joint]);
    rotvec_to_matrix(v)
}

fn angle_between(a: &DMat3, b: &DMat3) -> f64 {
    matrix_to_rotvec(&(a.transpose() * *b)).length()
}

/// Retargeting `skeleton` onto itself gives back every pose of `seeds`,
/// rotations and root alike, within 1e-9.
fn assert_identity(skeleton: &Skeleton, seeds: std::ops::Range<u32>) {
    let map = JointMap::automatic(skeleton, skeleton).unwrap();
    assert_eq!(map.pairs().count(), skeleton.joints().len());
    let retargeter = Retargeter::new(skeleton, skeleton, &map).unwrap();
    for seed in seeds {
        let source = pose(skeleton, seed);
        let source_f64: Vec<f64> = source.iter().map(|&v| v.into()).collect();
        let target = retargeter.apply(&source);
        for joint in 0..skeleton.joints().len() {
            let angle = angle_between(
                &rotation_at(&source_f64, joint),
                &rotation_at(&target, joint),
            );
            assert!(angle < 1e-9, "seed {seed}, joint {joint}: {angle} rad");
        }
        for axis in 0..3 {
            assert!(
                (source_f64[axis] - target[axis]).abs() < 1e-9,
                "root {axis}"
            );
        }
    }
}

#[test]
fn onto_its_own_skeleton_it_is_the_identity() {
    assert_identity(&genea(), 1..5);
}

/// `skeleton` with a rest rotation on every joint (turned as by `pose`) and
/// the offsets and end sites turned back, so that it stands exactly as before:
/// a rig as glTF exporters write them, whose bones rest rotated.
fn with_rest_rotations(skeleton: &Skeleton, seed: u32) -> Skeleton {
    let turns = pose(skeleton, seed);
    let mut world_rest: Vec<DMat3> = Vec::new();
    let joints = skeleton.joints().iter().enumerate().map(|(index, joint)| {
        let local = rotvec_to_matrix(glam::Vec3::from_slice(&turns[3 + 3 * index..]).as_dvec3());
        let parent = joint.parent.map_or(DMat3::IDENTITY, |p| world_rest[p]);
        world_rest.push(parent * local);
        Joint {
            offset: parent.transpose() * joint.offset,
            end_site: joint
                .end_site
                .map(|end| world_rest[index].transpose() * end),
            rest_rotation: DQuat::from_mat3(&local),
            ..joint.clone()
        }
    });
    let joints: Vec<Joint> = joints.collect();
    Skeleton::new(joints).unwrap()
}

#[test]
fn rest_rotations_on_both_sides_keep_the_identity() {
    assert_identity(&with_rest_rotations(&genea(), 7), 1..3);
}

#[test]
fn a_rig_whose_bones_rest_rotated_moves_as_the_same_rig_without() {
    let source = genea();
    let plain = mixamo();
    let rotated = with_rest_rotations(&plain, 11);
    let onto = |target: &Skeleton| {
        let map = JointMap::automatic(&source, target).unwrap();
        Retargeter::new(&source, target, &map).unwrap()
    };
    let (plain_retargeter, rotated_retargeter) = (onto(&plain), onto(&rotated));
    let head_top = rotated.joint_index("mixamorig:HeadTop_End").unwrap();
    for seed in 1..4 {
        let features = pose(&source, seed);
        let as_f32 = |v: Vec<f64>| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        let plain_features = plain_retargeter.apply(&features);
        let rotated_features = rotated_retargeter.apply(&features);
        let expected = WorldPose::of_features(&plain, &as_f32(plain_features));
        let moved = WorldPose::of_features(&rotated, &as_f32(rotated_features.clone()));
        for (joint, (want, have)) in expected.positions.iter().zip(&moved.positions).enumerate() {
            let apart = want.distance(*have);
            assert!(
                apart < 1e-3,
                "seed {seed}, {}: {apart} cm apart",
                plain.joints()[joint].name
            );
        }
        // An unmapped joint keeps its own rest rotation, not the identity.
        let rest = DMat3::from_quat(rotated.joints()[head_top].rest_rotation);
        let angle = angle_between(&rotation_at(&rotated_features, head_top), &rest);
        assert!(
            angle < 1e-9,
            "HeadTop_End: {angle} rad from its rest rotation"
        );
    }
}

#[test]
fn mixamo_names_pair_with_genea_bones() {
    let (source, target) = (genea(), mixamo());
    let map = JointMap::automatic(&source, &target).unwrap();
    let driver = |name: &str| {
        let t = target.joint_index(name).unwrap();
        map.source_of(t).map(|s| source.joints()[s].name.as_str())
    };
    for (mixamo_name, genea_name) in [
        ("mixamorig:Hips", "b_root"),
        ("mixamorig:Spine", "b_spine0"),
        ("mixamorig:Spine1", "b_spine2"),
        ("mixamorig:Spine2", "b_spine3"),
        ("mixamorig:Neck", "b_neck0"),
        ("mixamorig:Head", "b_head"),
        ("mixamorig:LeftShoulder", "b_l_shoulder"),
        ("mixamorig:LeftArm", "b_l_arm"),
        ("mixamorig:RightForeArm", "b_r_forearm"),
        ("mixamorig:LeftHand", "b_l_wrist"),
        ("mixamorig:LeftHandThumb1", "b_l_thumb1"),
        ("mixamorig:RightHandMiddle3", "b_r_middle3"),
        ("mixamorig:LeftUpLeg", "b_l_upleg"),
        ("mixamorig:RightLeg", "b_r_leg"),
        ("mixamorig:LeftEye", "b_l_eye"),
    ] {
        assert_eq!(driver(mixamo_name), Some(genea_name), "{mixamo_name}");
    }
    assert_eq!(driver("mixamorig:HeadTop_End"), None);
}

#[test]
fn aimed_bones_point_where_the_source_bones_point() {
    let (source, target) = (genea(), mixamo());
    let map = JointMap::automatic(&source, &target).unwrap();
    let retargeter = Retargeter::new(&source, &target, &map).unwrap();
    let mut aimed = 0;
    for seed in 1..4 {
        let source_features = pose(&source, seed);
        let target_features: Vec<f32> = retargeter
            .apply(&source_features)
            .iter()
            .map(|&v| v as f32)
            .collect();
        let from = WorldPose::of_features(&source, &source_features);
        let to = WorldPose::of_features(&target, &target_features);
        for (t, bone) in retargeter.bones.iter().enumerate() {
            let Some(Aim { source_end, .. }) = bone.as_ref().and_then(|b| b.aim.as_ref()) else {
                continue;
            };
            let end = (t + 1..target.joints().len())
                .find(|&c| map.source_of(c) == Some(*source_end))
                .unwrap();
            let s = bone.as_ref().unwrap().source;
            let want = from.positions[*source_end] - from.positions[s];
            let have = to.positions[end] - to.positions[t];
            let degrees = want.angle_between(have).to_degrees();
            assert!(degrees < 0.01, "{}: {degrees}°", target.joints()[t].name);
            aimed += 1;
        }
    }
    assert!(aimed > 3 * 30, "{aimed} aimed bones");
}

fn map_error(json: &str) -> String {
    JointMap::from_json(json, &genea(), &mixamo())
        .unwrap_err()
        .to_string()
}

#[test]
fn bad_joint_maps_say_what_is_wrong() {
    assert!(
        map_error(r#"{"b_nose": "mixamorig:Head"}"#)
            .contains("'b_nose' is not a joint of the source")
    );
    assert!(map_error(r#"{"b_head": "Head"}"#).contains("'Head' is not a joint of the target"));
    assert!(map_error(r#"{"b_head": 3}"#).contains("must be a string"));
    assert!(
        map_error(r#"{"b_head": "mixamorig:Head", "b_neck0": "mixamorig:Head"}"#)
            .contains("given twice")
    );
    assert!(map_error("{}").contains("nothing in the target maps"));
    assert!(map_error("{\n\"b_head\": ").starts_with("joint map: line 2"));
    let crossed =
        map_error(r#"{"b_r_arm": "mixamorig:LeftArm", "b_l_wrist": "mixamorig:LeftHand"}"#);
    assert!(
        crossed.contains("'b_l_wrist' is not below 'b_r_arm'"),
        "{crossed}"
    );
}

#[test]
fn a_map_without_the_hips_cannot_place_the_figure() {
    let (source, target) = (genea(), mixamo());
    let map = JointMap::from_json(r#"{"b_head": "mixamorig:Head"}"#, &source, &target).unwrap();
    let err = Retargeter::new(&source, &target, &map).unwrap_err();
    assert_eq!(err, RetargetError::NoTargetHips("b_root".into()));
}
