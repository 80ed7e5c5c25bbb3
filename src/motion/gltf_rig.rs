//! Target skeletons from glTF 2.0 files (`.gltf`, `.glb`): the joints of the
//! file's first skin with their names, parents, offsets (the nodes'
//! translations) and rest rotations (the nodes' rotations), the pose the
//! character stands in when the file is loaded. Only the JSON part is read:
//! driving the bones needs no buffers, meshes or images. Poses on such a rig
//! are in the space of its root joint's parent (the armature), which is where
//! a client sets them: node translations and rotations, rest included.

use std::collections::HashMap;
use std::path::Path;

use glam::{DQuat, DVec3};

use super::rotation::Axis;
use super::skeleton::{Channel, Joint, Skeleton};
use crate::error::FileError;

/// How far a joint's scale may be from 1 and still be driven.
const SCALE_TOLERANCE: f32 = 1e-3;

/// The skeleton of the first skin of a `.gltf` or `.glb` file; errors name
/// the file and what in it cannot be driven.
pub fn load(path: &Path) -> Result<Skeleton, FileError> {
    let bytes = std::fs::read(path).map_err(|e| FileError::io(path, e))?;
    skeleton_of(&bytes).map_err(|message| FileError::invalid(path, message))
}

/// The skeleton of the first skin of glTF JSON or GLB bytes.
pub fn skeleton_of(bytes: &[u8]) -> Result<Skeleton, String> {
    let gltf = gltf::Gltf::from_slice(bytes).map_err(|e| format!("not a glTF 2.0 file: {e}"))?;
    let skin = gltf
        .skins()
        .next()
        .ok_or("the file has no skin: a target rig needs a skinned character")?;
    let joints: Vec<gltf::Node> = skin.joints().collect();
    let parents = node_parents(&gltf)?;
    let is_joint: HashMap<usize, usize> = joints
        .iter()
        .enumerate()
        .map(|(position, node)| (node.index(), position))
        .collect();
    let root = single_root(&joints, &parents, &is_joint)?;
    let mut ordered: Vec<Joint> = Vec::with_capacity(joints.len());
    let mut stack = vec![(root.clone(), None)];
    while let Some((node, parent)) = stack.pop() {
        let index = ordered.len();
        ordered.push(joint_of(&node, parent)?);
        // Pushed in reverse so that children come out in the file's order.
        let children: Vec<gltf::Node> = node
            .children()
            .filter(|c| is_joint.contains_key(&c.index()))
            .collect();
        stack.extend(children.into_iter().rev().map(|c| (c, Some(index))));
    }
    Skeleton::new(ordered)
}

/// Every node's parent node; a node that two nodes claim is an error.
fn node_parents(gltf: &gltf::Gltf) -> Result<HashMap<usize, usize>, String> {
    let mut parents = HashMap::new();
    for node in gltf.nodes() {
        for child in node.children() {
            if parents.insert(child.index(), node.index()).is_some() {
                return Err(format!(
                    "node '{}' is the child of two nodes (glTF nodes form trees)",
                    name_of(&child)
                ));
            }
        }
    }
    Ok(parents)
}

/// The skin's one root joint: the only joint whose parent node is not a
/// joint of the skin.
fn single_root<'a>(
    joints: &[gltf::Node<'a>],
    parents: &HashMap<usize, usize>,
    is_joint: &HashMap<usize, usize>,
) -> Result<gltf::Node<'a>, String> {
    let roots: Vec<&gltf::Node> = joints
        .iter()
        .filter(|j| {
            parents
                .get(&j.index())
                .is_none_or(|p| !is_joint.contains_key(p))
        })
        .collect();
    match roots.as_slice() {
        [root] => Ok((*root).clone()),
        [] => Err("the skin's joints form a cycle".into()),
        several => Err(format!(
            "the skin's joints form {} separate trees (roots {}); a target rig is one hierarchy \
             (are there joints under a node that is not a joint of the skin?)",
            several.len(),
            several
                .iter()
                .map(|n| format!("'{}'", name_of(n)))
                .collect::<Vec<_>>()
                .join(", ")
        )),
    }
}

fn joint_of(node: &gltf::Node, parent: Option<usize>) -> Result<Joint, String> {
    let (translation, rotation, scale) = node.transform().decomposed();
    if scale.iter().any(|s| (s - 1.0).abs() > SCALE_TOLERANCE) {
        return Err(format!(
            "joint '{}' has scale {scale:?}: only unscaled joints can be driven (apply the scale to the rig)",
            name_of(node)
        ));
    }
    let [x, y, z, w] = rotation.map(f64::from);
    let rotation_channels = [Axis::Z, Axis::X, Axis::Y].map(Channel::Rotation);
    let channels = match parent {
        None => [Axis::X, Axis::Y, Axis::Z]
            .map(Channel::Position)
            .into_iter()
            .chain(rotation_channels)
            .collect(),
        Some(_) => rotation_channels.to_vec(),
    };
    Ok(Joint {
        name: name_of(node),
        parent,
        offset: DVec3::from_array(translation.map(f64::from)),
        channels,
        end_site: None,
        rest_rotation: DQuat::from_xyzw(x, y, z, w).normalize(),
    })
}

/// The node's name, or `node_N` for a node without one.
fn name_of(node: &gltf::Node) -> String {
    node.name()
        .map_or_else(|| format!("node_{}", node.index()), str::to_string)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node(
        name: &str,
        translation: [f64; 3],
        rotation: [f64; 4],
        children: &[usize],
    ) -> serde_json::Value {
        serde_json::json!({"name": name, "translation": translation, "rotation": rotation, "children": children})
    }

    fn document(nodes: Vec<serde_json::Value>, joints: &[usize]) -> Vec<u8> {
        serde_json::json!({
            "asset": {"version": "2.0"},
            "nodes": nodes,
            "skins": [{"joints": joints}],
        })
        .to_string()
        .into_bytes()
    }

    const TURN: [f64; 4] = [
        0.0,
        0.0,
        std::f64::consts::FRAC_1_SQRT_2,
        std::f64::consts::FRAC_1_SQRT_2,
    ];

    #[test]
    fn skin_joints_come_parents_first_with_their_rest_rotations() {
        let nodes = vec![
            node("Armature", [0.0; 3], [0.0, 0.0, 0.0, 1.0], &[1]),
            node("Hips", [0.0, 100.0, 0.0], TURN, &[3, 2]),
            node("Head", [0.0, 50.0, 0.0], [0.0, 0.0, 0.0, 1.0], &[]),
            node("Spine", [0.0, 10.0, 0.0], [0.0, 0.0, 0.0, 1.0], &[]),
        ];
        let s = skeleton_of(&document(nodes, &[2, 3, 1])).unwrap();
        let names: Vec<&str> = s.joints().iter().map(|j| j.name.as_str()).collect();
        assert_eq!(names, ["Hips", "Spine", "Head"]);
        assert_eq!(s.joints()[0].parent, None);
        assert_eq!(s.joints()[2].parent, Some(0));
        assert_eq!(s.joints()[0].offset, DVec3::new(0.0, 100.0, 0.0));
        let turn = DQuat::from_array(TURN);
        assert!(s.joints()[0].rest_rotation.angle_between(turn) < 1e-6);
        assert_eq!(s.joints()[0].channels.len(), 6);
        assert_eq!(s.joints()[1].channels.len(), 3);
    }

    #[test]
    fn rigs_that_cannot_be_driven_are_named() {
        let identity = [0.0, 0.0, 0.0, 1.0];
        let err = |bytes: Vec<u8>| skeleton_of(&bytes).unwrap_err();
        assert!(err(b"{".to_vec()).starts_with("not a glTF 2.0 file"));
        let no_skin = serde_json::json!({"asset": {"version": "2.0"}, "nodes": []});
        assert!(err(no_skin.to_string().into_bytes()).contains("no skin"));
        let two_trees = vec![
            node("Armature", [0.0; 3], identity, &[1, 2]),
            node("Hips", [0.0; 3], identity, &[]),
            node("Other", [0.0; 3], identity, &[]),
        ];
        let message = err(document(two_trees, &[1, 2]));
        assert!(
            message.contains("2 separate trees (roots 'Hips', 'Other')"),
            "{message}"
        );
        let mut scaled = node("Hips", [0.0; 3], identity, &[]);
        scaled["scale"] = serde_json::json!([2.0, 2.0, 2.0]);
        let message = err(document(vec![scaled], &[0]));
        assert!(
            message.contains("joint 'Hips' has scale [2.0, 2.0, 2.0]"),
            "{message}"
        );
        let unnamed = serde_json::json!([{"children": [1]}, {"children": [0]}]);
        let cycle = serde_json::json!({"asset": {"version": "2.0"}, "nodes": unnamed, "skins": [{"joints": [0, 1]}]});
        let message = err(cycle.to_string().into_bytes());
        assert!(message.contains("cycle"), "{message}");
    }
}
