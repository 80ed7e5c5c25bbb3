//! Retargeting the default model's poses onto other rigs, over a clip of
//! real speech (cold_corpus of ../shared/data/speech-real): the Mixamo rig of
//! ../shared/data/bvh (mixamorig names, T-pose) and the shipped Unity-named
//! A-pose rig (models/rigs/unity-apose.bvh, smaller, XYZ channels), and the
//! Mixamo rig as a glTF skin whose bones rest rotated as Blender exports them
//! (models/rigs/mixamo-blender.glb). Every
//! mapped bone points where its source bone points, hands stay on their side,
//! palms are not turned over, and a session streamed with a target gives
//! exactly what offline generation with that target writes.

use std::path::Path;
use std::sync::{Arc, OnceLock};

use glam::DVec3;
use recell::audio::{Pcm, read_wav};
use recell::model::Model;
use recell::motion::Skeleton;
use recell::motion::kinematics::joint_positions;
use recell::motion::pose::frame_from_pose_features;
use recell::motion::retarget::{JointMap, Retargeter};
use recell::stream::{Batcher, Pose, RotationFormat, Session, SessionOptions, generate};

const MIXAMO: &str = "../shared/data/bvh/test_freebvh.bvh";
const UNITY_APOSE: &str = "models/rigs/unity-apose.bvh";
const MIXAMO_GLB: &str = "models/rigs/mixamo-blender.glb";
const MIXAMO_BVH: &str = "models/rigs/mixamo-tpose.bvh";

fn model() -> Arc<Model> {
    static MODEL: OnceLock<Arc<Model>> = OnceLock::new();
    MODEL
        .get_or_init(|| Arc::new(Model::load(Path::new("models/default"), &[1]).unwrap()))
        .clone()
}

fn speech() -> &'static Pcm {
    static SPEECH: OnceLock<Pcm> = OnceLock::new();
    SPEECH
        .get_or_init(|| read_wav(Path::new("../shared/data/speech-real/cold_corpus.wav")).unwrap())
}

/// The model's own poses of the speech.
fn source_poses() -> &'static [Pose] {
    static POSES: OnceLock<Vec<Pose>> = OnceLock::new();
    POSES.get_or_init(|| {
        generate(&model(), speech(), None, RotationFormat::Rotvec, None)
            .unwrap()
            .poses
    })
}

fn retargeter(target: &str) -> Arc<Retargeter> {
    Arc::new(Retargeter::load(&model().bundle.skeleton, Path::new(target), None).unwrap())
}

/// World joint positions of pose features on a skeleton.
fn positions(skeleton: &Skeleton, features: &[f32]) -> Vec<DVec3> {
    joint_positions(skeleton, &frame_from_pose_features(skeleton, features))
}

/// Bones by their GENEA joints: each mapped joint and the joint it points
/// at along its chain.
fn bones() -> Vec<(String, String)> {
    let mut bones: Vec<(String, String)> = [
        ("b_root", "b_spine0"),
        ("b_spine0", "b_spine2"),
        ("b_spine2", "b_spine3"),
        ("b_spine3", "b_neck0"),
        ("b_neck0", "b_head"),
    ]
    .map(|(a, b)| (a.to_string(), b.to_string()))
    .to_vec();
    for side in ["l", "r"] {
        let mut chain =
            |a: &str, b: &str| bones.push((format!("b_{side}_{a}"), format!("b_{side}_{b}")));
        chain("shoulder", "arm");
        chain("arm", "forearm");
        chain("forearm", "wrist");
        chain("wrist", "middle1");
        chain("upleg", "leg");
        chain("leg", "foot");
        for finger in ["thumb", "index", "middle", "ring", "pinky"] {
            chain(&format!("{finger}1"), &format!("{finger}2"));
            chain(&format!("{finger}2"), &format!("{finger}3"));
        }
    }
    bones
}

struct Rig {
    retargeter: Arc<Retargeter>,
    map: JointMap,
}

impl Rig {
    fn new(target: &str) -> Self {
        let retargeter = retargeter(target);
        let map = JointMap::automatic(retargeter.source(), retargeter.target()).unwrap();
        Self { retargeter, map }
    }

    /// The target joint driven by the GENEA joint `name`.
    fn driven_by(&self, name: &str) -> usize {
        let source = self.retargeter.source().joint_index(name).unwrap();
        (0..self.retargeter.target().joints().len())
            .find(|&t| self.map.source_of(t) == Some(source))
            .unwrap_or_else(|| panic!("nothing in the target is driven by {name}"))
    }

    /// Per frame of the speech: world positions of the source and the target.
    fn frames(&self) -> Vec<(Vec<DVec3>, Vec<DVec3>)> {
        let (source, target) = (self.retargeter.source(), self.retargeter.target());
        source_poses()
            .iter()
            .map(|pose| {
                let retargeted = to_f32(&self.retargeter.apply(&pose.features));
                (
                    positions(source, &pose.features),
                    positions(target, &retargeted),
                )
            })
            .collect()
    }
}

fn angle_degrees(a: DVec3, b: DVec3) -> f64 {
    a.angle_between(b).to_degrees()
}

fn check_rig(target: &str) {
    let rig = Rig::new(target);
    let source = rig.retargeter.source();
    let index = |name: &str| source.joint_index(name).unwrap();
    let frames = rig.frames();
    assert!(frames.len() > 600, "{} frames", frames.len());
    let mut worst = (0.0, String::new());
    for (from, to) in bones() {
        let (s_from, s_to) = (index(&from), index(&to));
        let (t_from, t_to) = (rig.driven_by(&from), rig.driven_by(&to));
        for (source_at, target_at) in &frames {
            let degrees = angle_degrees(
                source_at[s_to] - source_at[s_from],
                target_at[t_to] - target_at[t_from],
            );
            if degrees > worst.0 {
                worst = (degrees, format!("{from} -> {to}"));
            }
        }
    }
    assert!(
        worst.0 < 5.0,
        "{target}: {} is {:.2}° off",
        worst.1,
        worst.0
    );

    // Both stand on the ground: the lowest joint is as near the floor.
    let lowest = |at: &[DVec3]| at.iter().map(|p| p.y).fold(f64::INFINITY, f64::min);
    for (source_at, target_at) in &frames {
        let (source_low, target_low) = (lowest(source_at), lowest(target_at));
        assert!(
            (target_low - source_low).abs() < 5.0,
            "{target}: feet at {target_low} cm, the model's at {source_low}"
        );
    }

    // Hands on their own side: along the line from the right hip to the left
    // hip, the left wrist lies to the left of the right wrist in every frame,
    // on both figures.
    let lateral = |at: &[DVec3], hips: (usize, usize)| at[hips.0] - at[hips.1];
    let source_hips = (index("b_l_upleg"), index("b_r_upleg"));
    let target_hips = (rig.driven_by("b_l_upleg"), rig.driven_by("b_r_upleg"));
    let source_wrists = (index("b_l_wrist"), index("b_r_wrist"));
    let target_wrists = (rig.driven_by("b_l_wrist"), rig.driven_by("b_r_wrist"));
    for (source_at, target_at) in &frames {
        let side = |at: &[DVec3], hips, wrists: (usize, usize)| {
            (at[wrists.0] - at[wrists.1]).dot(lateral(at, hips))
        };
        assert!(side(source_at, source_hips, source_wrists) > 0.0);
        assert!(
            side(target_at, target_hips, target_wrists) > 0.0,
            "{target}"
        );
    }

    // Palms not turned over: the line across the knuckles (index to little
    // finger) keeps its direction.
    let mut worst_palm: f64 = 0.0;
    for side in ["l", "r"] {
        let knuckles = (format!("b_{side}_index1"), format!("b_{side}_pinky1"));
        let (s_a, s_b) = (index(&knuckles.0), index(&knuckles.1));
        let (t_a, t_b) = (rig.driven_by(&knuckles.0), rig.driven_by(&knuckles.1));
        for (source_at, target_at) in &frames {
            let degrees = angle_degrees(
                source_at[s_b] - source_at[s_a],
                target_at[t_b] - target_at[t_a],
            );
            worst_palm = worst_palm.max(degrees);
        }
    }
    assert!(
        worst_palm < 15.0,
        "{target}: the palm turns {worst_palm:.1}°"
    );
    eprintln!(
        "{target}: bones within {:.3}° ({}), knuckle line within {worst_palm:.1}°",
        worst.0, worst.1
    );
}

#[test]
fn the_mixamo_rig_follows_the_model() {
    check_rig(MIXAMO);
}

#[test]
fn an_a_pose_rig_with_unity_names_follows_the_model() {
    check_rig(UNITY_APOSE);
}

#[test]
fn a_gltf_rig_whose_bones_rest_rotated_follows_the_model() {
    check_rig(MIXAMO_GLB);
}

/// Height of joint `hips` over the lowest joint or end site, at rest (every
/// rotation at zero), along Y.
fn hip_height(skeleton: &Skeleton, hips: usize) -> f64 {
    let mut rest: Vec<DVec3> = Vec::new();
    for joint in skeleton.joints() {
        let parent = joint.parent.map_or(DVec3::ZERO, |p| rest[p]);
        rest.push(parent + joint.offset);
    }
    let ends = skeleton
        .joints()
        .iter()
        .zip(&rest)
        .filter_map(|(joint, at)| joint.end_site.map(|end| *at + end));
    let lowest = rest
        .iter()
        .copied()
        .chain(ends)
        .map(|p| p.y)
        .fold(f64::INFINITY, f64::min);
    rest[hips].y - lowest
}

#[test]
fn the_hips_move_in_proportion_to_the_rig() {
    // The default model keeps its root in place, so the speech's poses are
    // moved about by hand: a sway of up to 20 cm and a bob of 5 cm.
    let rig = Rig::new(UNITY_APOSE);
    let (source, target) = (rig.retargeter.source(), rig.retargeter.target());
    let source_hips = source.joint_index("b_root").unwrap();
    let target_hips = rig.driven_by("b_root");
    let hips_at =
        |skeleton: &Skeleton, hips: usize, features: &[f32]| positions(skeleton, features)[hips];
    let mut travel = (0.0, 0.0);
    let rest_source = hips_at(source, source_hips, &source_poses()[0].features);
    let rest_target = hips_at(
        target,
        target_hips,
        &to_f32(&rig.retargeter.apply(&source_poses()[0].features)),
    );
    for (frame, pose) in source_poses().iter().enumerate().step_by(10) {
        let mut features = pose.features.clone();
        let phase = frame as f32 / 30.0;
        features[0] += 20.0 * phase.sin();
        features[1] += 5.0 * (3.0 * phase).sin();
        let moved_target = to_f32(&rig.retargeter.apply(&features));
        let source_travel = (hips_at(source, source_hips, &features) - rest_source).length();
        let target_travel = (hips_at(target, target_hips, &moved_target) - rest_target).length();
        travel = (travel.0 + source_travel, travel.1 + target_travel);
    }
    let heights = hip_height(target, target_hips) / hip_height(source, source_hips);
    let ratio = travel.1 / travel.0;
    assert!(
        (ratio / heights - 1.0).abs() < 0.01,
        "travel ratio {ratio}, hip heights {heights}"
    );
    assert!(
        heights < 0.99,
        "the A-pose rig is the smaller one: {heights}"
    );
}

fn to_f32(features: &[f64]) -> Vec<f32> {
    features.iter().map(|&v| v as f32).collect()
}

#[test]
fn streaming_with_a_target_equals_offline_generation_with_it() {
    let target = retargeter(MIXAMO);
    let offline = generate(
        &model(),
        speech(),
        None,
        RotationFormat::QuatXyzw,
        Some(target.clone()),
    )
    .unwrap()
    .poses;
    assert_eq!(offline.len(), source_poses().len());
    assert_eq!(
        offline[0].rotations.len(),
        4 * target.target().joints().len()
    );
    let mut options = SessionOptions::new(speech().sample_rate, false);
    options.rotation = RotationFormat::QuatXyzw;
    options.target = Some(target);
    let mut session = Session::new(model(), options).unwrap();
    let mut inference = model().inference().unwrap();
    let mut streamed = Vec::new();
    for chunk in speech().samples.chunks(797) {
        session.push_audio(chunk).unwrap();
        Batcher::default()
            .run_until_idle(&mut [&mut session], &mut inference)
            .unwrap();
        streamed.extend(session.take_poses());
    }
    session.finish().unwrap();
    Batcher::default()
        .run_until_idle(&mut [&mut session], &mut inference)
        .unwrap();
    streamed.extend(session.take_poses());
    let json = |poses: &[Pose]| poses.iter().map(Pose::to_json).collect::<Vec<_>>();
    assert_eq!(json(&streamed), json(&offline));
}

// ---- `recell generate --target` ----

const MARY_WAV: &str = "tests/data/speech/mary.wav";

fn recell(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_recell"))
        .args(args)
        .output()
        .expect("the recell binary runs")
}

/// Runs `recell generate` on mary.wav with `extra` arguments, expecting
/// failure; returns its message.
fn generate_failure(dir: &Path, extra: &[&str]) -> String {
    let out = dir.join("out.bvh");
    let mut args = vec!["generate", MARY_WAV, "-o", out.to_str().unwrap()];
    args.extend(extra);
    let output = recell(&args);
    let message = String::from_utf8_lossy(&output.stderr).into_owned();
    assert!(!output.status.success(), "expected failure for {extra:?}");
    assert!(!message.contains("panicked"), "{message}");
    message
}

/// Runs `recell generate` on mary.wav onto `rig` with `extra` arguments
/// and reads the BVH it writes.
fn generate_onto(dir: &Path, rig: &str, extra: &[&str]) -> recell::motion::Motion {
    let name = Path::new(rig).file_stem().unwrap().display().to_string();
    let out = dir.join(format!("{name}.bvh"));
    let mut args = vec![
        "generate",
        MARY_WAV,
        "--target",
        rig,
        "-o",
        out.to_str().unwrap(),
    ];
    args.extend(extra);
    let output = recell(&args);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    recell::motion::Motion::read(&out).unwrap()
}

#[test]
fn generate_writes_the_bvh_on_the_target_rig() {
    let dir = tempfile::tempdir().unwrap();
    let written = generate_onto(dir.path(), UNITY_APOSE, &[]);
    let rig = recell::motion::Motion::read(Path::new(UNITY_APOSE)).unwrap();
    assert!(written.skeleton.same_hierarchy(&rig.skeleton));
    // Every frame's joints sit where the library's retargeting puts them, to
    // the BVH's six decimals.
    let pcm = read_wav(Path::new(MARY_WAV)).unwrap();
    let target = retargeter(UNITY_APOSE);
    let expected = generate(
        &model(),
        &pcm,
        None,
        RotationFormat::Rotvec,
        Some(target.clone()),
    )
    .unwrap()
    .poses;
    assert_eq!(written.frame_count(), expected.len());
    for (frame, pose) in expected.iter().enumerate() {
        let from_file = joint_positions(&written.skeleton, written.frame(frame));
        let from_library = positions(target.target(), &pose.features);
        for (a, b) in from_file.iter().zip(&from_library) {
            assert!((*a - *b).length() < 1e-3, "frame {frame}: {a} against {b}");
        }
    }
}

#[test]
fn a_glb_rig_moves_exactly_as_the_same_rig_in_bvh() {
    // The same bones, one rig resting at zero rotations, the other with every
    // bone rotated along itself: the BVH written for the glTF rig carries its
    // nodes' absolute rotations, rest included, and every joint lands where
    // it does on the BVH rig.
    let dir = tempfile::tempdir().unwrap();
    let from_glb = generate_onto(dir.path(), MIXAMO_GLB, &[]);
    let from_bvh = generate_onto(dir.path(), MIXAMO_BVH, &[]);
    assert_eq!(
        from_glb.skeleton.joints().len(),
        from_bvh.skeleton.joints().len()
    );
    assert_eq!(from_glb.frame_count(), from_bvh.frame_count());
    let mut worst: f64 = 0.0;
    for frame in 0..from_glb.frame_count() {
        let glb = joint_positions(&from_glb.skeleton, from_glb.frame(frame));
        let bvh = joint_positions(&from_bvh.skeleton, from_bvh.frame(frame));
        for (joint, bvh_at) in from_bvh.skeleton.joints().iter().zip(&bvh) {
            let at = glb[from_glb.skeleton.joint_index(&joint.name).unwrap()];
            worst = worst.max(at.distance(*bvh_at));
        }
    }
    assert!(worst < 1e-3, "{worst} cm apart");
    // ...though its bones do rest rotated: the shoulder turned sideways.
    let rig = recell::motion::load_skeleton(Path::new(MIXAMO_GLB)).unwrap();
    let shoulder = &rig.joints()[rig.joint_index("mixamorig:LeftShoulder").unwrap()];
    assert!(shoulder.rest_rotation.angle_between(glam::DQuat::IDENTITY) > 1.0);
}

#[test]
fn a_joint_map_file_drives_only_the_joints_it_names() {
    let dir = tempfile::tempdir().unwrap();
    let map = dir.path().join("map.json");
    std::fs::write(
        &map,
        r#"{"b_root": "Hips", "b_l_arm": "LeftUpperArm", "b_l_forearm": "LeftLowerArm"}"#,
    )
    .unwrap();
    let written = generate_onto(dir.path(), UNITY_APOSE, &["--map", map.to_str().unwrap()]);
    let skeleton = &written.skeleton;
    let rotation_channels = |joint: &str, frame: usize| {
        let index = skeleton.joint_index(joint).unwrap();
        let range = skeleton.channel_range(index);
        let values = &written.frame(frame)[range];
        values[values.len() - 3..].to_vec()
    };
    let moves = |joint: &str| {
        (1..written.frame_count())
            .any(|f| rotation_channels(joint, f) != rotation_channels(joint, 0))
    };
    assert!(moves("LeftUpperArm") && moves("LeftLowerArm"));
    // Unmapped joints keep their rest pose relative to their parents: the
    // right arm, hanging from an unmapped chest, does not move at all.
    assert!(!moves("RightUpperArm") && !moves("RightLowerArm") && !moves("Head"));
}

#[test]
fn bad_targets_on_the_command_line_say_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, text: &str| {
        let path = dir.path().join(name);
        std::fs::write(&path, text).unwrap();
        path.to_str().unwrap().to_string()
    };
    let message = generate_failure(dir.path(), &["--target", "no-such-rig.bvh"]);
    assert!(message.contains("no-such-rig.bvh"), "{message}");

    let broken = write("broken.bvh", "HIERARCHY\nROOT Hips\n{\n\tOFFSET 0 0\n}\n");
    let message = generate_failure(dir.path(), &["--target", &broken]);
    assert!(message.contains("broken.bvh:5:"), "{message}");

    let joint = |name: &str, parent: &str| {
        format!(
            r#"{{"name":"{name}","parent":"{parent}","offset":[0,1,0],"channels":["Zrotation"],"end_site":null}}"#
        )
    };
    let cycle = write(
        "cycle.json",
        &format!(
            r#"{{"joints":[{},{}]}}"#,
            joint("Hips", "Spine"),
            joint("Spine", "Hips")
        ),
    );
    let message = generate_failure(dir.path(), &["--target", &cycle]);
    assert!(
        message.contains("joints Hips -> Spine -> Hips form a cycle"),
        "{message}"
    );
    let orphan = write(
        "orphan.json",
        &format!(
            r#"{{"joints":[{},{}]}}"#,
            joint("Hips", "Spine").replace(r#""parent":"Spine""#, r#""parent":null"#),
            joint("Head", "Neck")
        ),
    );
    let message = generate_failure(dir.path(), &["--target", &orphan]);
    assert!(
        message
            .contains("orphan.json:1: joint 'Head': parent 'Neck' is not a joint of the skeleton"),
        "{message}"
    );

    let rig = |root: &str, child: &str| {
        format!(
            "HIERARCHY\nROOT {root}\n{{\n\tOFFSET 0 0 0\n\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n\tJOINT {child}\n\t{{\n\t\tOFFSET 0 10 0\n\t\tCHANNELS 3 Zrotation Xrotation Yrotation\n\t\tEnd Site\n\t\t{{\n\t\t\tOFFSET 0 5 0\n\t\t}}\n\t}}\n}}\nMOTION\nFrames: 0\nFrame Time: 0.0333333\n"
        )
    };
    let strange = write("strange.bvh", &rig("Body", "Thing"));
    let message = generate_failure(dir.path(), &["--target", &strange]);
    assert!(
        message.contains("strange.bvh: nothing in the target maps"),
        "{message}"
    );

    let no_hips = write("no-hips.bvh", &rig("Chest", "Head"));
    let message = generate_failure(dir.path(), &["--target", &no_hips]);
    assert!(
        message.contains("no target joint is mapped to the source's hips 'b_root'"),
        "{message}"
    );

    let map = write("map.json", r#"{"b_root": "Pelvis"}"#);
    let message = generate_failure(dir.path(), &["--target", UNITY_APOSE, "--map", &map]);
    assert!(
        message.contains("map.json: joint map: 'b_root': 'Pelvis' is not a joint of the target"),
        "{message}"
    );

    let message = generate_failure(dir.path(), &["--map", &map]);
    assert!(message.contains("--target"), "{message}");

    let not_gltf = write("broken.glb", "glTF but not really");
    let message = generate_failure(dir.path(), &["--target", &not_gltf]);
    assert!(
        message.contains("broken.glb: not a glTF 2.0 file"),
        "{message}"
    );
    let skinless = write(
        "skinless.gltf",
        r#"{"asset": {"version": "2.0"}, "nodes": [{"name": "Hips"}]}"#,
    );
    let message = generate_failure(dir.path(), &["--target", &skinless]);
    assert!(
        message.contains("skinless.gltf: the file has no skin"),
        "{message}"
    );
}
