//! Which humanoid bone a joint is, read from its name. Rigs name the same bone
//! in many ways (`mixamorig:LeftForeArm`, Unity's `LeftLowerArm`, VRM's
//! `J_Bip_L_LowerArm`, Unreal's `lowerarm_l`, GENEA's `b_l_forearm`); this
//! module reduces a name to a side and a bone so that two rigs can be paired
//! without a hand-written joint map.

/// The side of the body a joint belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Side {
    Centre,
    Left,
    Right,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Finger {
    Thumb,
    Index,
    Middle,
    Ring,
    Little,
}

/// A humanoid bone. The spine and the neck may be chains of several joints
/// of the same bone; they are paired by their order along the chain.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Bone {
    Hips,
    Spine,
    Neck,
    Head,
    Jaw,
    Eye,
    Shoulder,
    UpperArm,
    LowerArm,
    Hand,
    /// A finger's segment: 0 the metacarpal, 1 to 3 from the palm outwards.
    Finger(Finger, u8),
    UpperLeg,
    LowerLeg,
    Foot,
    Toes,
}

/// What a joint's name says it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Role {
    pub bone: Bone,
    pub side: Side,
}

/// How sure a name is: a rig's `root` is its hips only when nothing is
/// called hips or pelvis (Unreal's `root` lies on the floor below the pelvis).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Certainty {
    Fallback,
    Named,
}

/// Prefixes that rigs put before every bone name, as lower-case tokens.
const RIG_PREFIXES: [&[&str]; 7] = [
    &["mixamorig"],
    &["j", "bip"],
    &["bip01"],
    &["bip001"],
    &["cc", "base"],
    &["def"],
    &["b"],
];

/// The role a joint name stands for, if it names a humanoid bone.
pub fn role_of(name: &str) -> Option<(Role, Certainty)> {
    let mut tokens = tokens(strip_namespace(name));
    for prefix in RIG_PREFIXES {
        if tokens.len() > prefix.len() && tokens.iter().zip(prefix).all(|(t, p)| t == p) {
            tokens.drain(..prefix.len());
            break;
        }
    }
    let side = take_side(&mut tokens);
    // VRM marks centre bones with a `C` token (`J_Bip_C_Hips`).
    if tokens.len() > 1 && tokens[0] == "c" {
        tokens.remove(0);
    }
    let core = tokens.concat();
    let (bone, certainty) = bone_of(&core)?;
    Some((Role { bone, side }, certainty))
}

/// The part after the last `:` or `|` (`mixamorig:Hips`, `Armature|Hips`).
fn strip_namespace(name: &str) -> &str {
    name.rsplit([':', '|']).next().unwrap_or(name)
}

/// Lower-case words of a name, split at separators and at lower-to-upper
/// case changes (`LeftHandThumb1` gives `left`, `hand`, `thumb1`).
fn tokens(name: &str) -> Vec<String> {
    let mut tokens = Vec::new();
    let mut current = String::new();
    let mut previous_lower = false;
    for c in name.chars() {
        if !c.is_ascii_alphanumeric() {
            flush(&mut tokens, &mut current);
            previous_lower = false;
            continue;
        }
        if c.is_ascii_uppercase() && previous_lower {
            flush(&mut tokens, &mut current);
        }
        previous_lower = c.is_ascii_lowercase() || c.is_ascii_digit();
        current.push(c.to_ascii_lowercase());
    }
    flush(&mut tokens, &mut current);
    tokens
}

fn flush(tokens: &mut Vec<String>, current: &mut String) {
    if !current.is_empty() {
        tokens.push(std::mem::take(current));
    }
}

/// Removes the side marker (`left`, `l`, `right`, `r` as the first or last
/// word, or `left`/`right` fused to the front of the first) and returns it.
fn take_side(tokens: &mut Vec<String>) -> Side {
    if tokens.len() < 2 {
        return fused_side(tokens);
    }
    for at in [0, tokens.len() - 1] {
        let side = match tokens[at].as_str() {
            "l" | "left" => Side::Left,
            "r" | "right" => Side::Right,
            _ => continue,
        };
        tokens.remove(at);
        return side;
    }
    fused_side(tokens)
}

fn fused_side(tokens: &mut [String]) -> Side {
    let Some(first) = tokens.first_mut() else {
        return Side::Centre;
    };
    for (word, side) in [("left", Side::Left), ("right", Side::Right)] {
        if first.len() > word.len() && first.starts_with(word) {
            first.drain(..word.len());
            return side;
        }
    }
    Side::Centre
}

/// The bone named by the side-less, prefix-less, lower-case core of a name.
fn bone_of(core: &str) -> Option<(Bone, Certainty)> {
    let named = |bone| Some((bone, Certainty::Named));
    match core {
        "hips" | "hip" | "pelvis" => return named(Bone::Hips),
        "root" => return Some((Bone::Hips, Certainty::Fallback)),
        "chest" | "upperchest" => return named(Bone::Spine),
        "head" => return named(Bone::Head),
        "jaw" => return named(Bone::Jaw),
        "eye" => return named(Bone::Eye),
        "shoulder" | "clavicle" | "collar" | "collarbone" => return named(Bone::Shoulder),
        "arm" | "upperarm" => return named(Bone::UpperArm),
        "forearm" | "lowerarm" => return named(Bone::LowerArm),
        "hand" | "wrist" => return named(Bone::Hand),
        "upleg" | "upperleg" | "thigh" => return named(Bone::UpperLeg),
        "leg" | "lowerleg" | "calf" | "shin" => return named(Bone::LowerLeg),
        "foot" | "ankle" => return named(Bone::Foot),
        "toebase" | "toes" | "toe" | "ball" => return named(Bone::Toes),
        _ => {}
    }
    if numbered(core, "spine").is_some() {
        return named(Bone::Spine);
    }
    if numbered(core, "neck").is_some() {
        return named(Bone::Neck);
    }
    finger_of(core.strip_prefix("hand").unwrap_or(core)).and_then(named)
}

/// `word` followed by nothing or by digits only.
fn numbered<'a>(core: &'a str, word: &str) -> Option<&'a str> {
    let rest = core.strip_prefix(word)?;
    rest.bytes().all(|b| b.is_ascii_digit()).then_some(rest)
}

fn finger_of(core: &str) -> Option<Bone> {
    const FINGERS: [(&str, Finger); 6] = [
        ("thumb", Finger::Thumb),
        ("index", Finger::Index),
        ("middle", Finger::Middle),
        ("ring", Finger::Ring),
        ("pinky", Finger::Little),
        ("little", Finger::Little),
    ];
    let (rest, finger) = FINGERS
        .iter()
        .find_map(|(word, finger)| Some((core.strip_prefix(word)?, *finger)))?;
    let segment = match rest {
        "metacarpal" => 0,
        "proximal" => 1,
        "intermediate" => 2,
        "distal" => 3,
        digits if !digits.is_empty() && digits.bytes().all(|b| b.is_ascii_digit()) => {
            digits.parse().ok().filter(|n| *n <= 3)?
        }
        _ => return None,
    };
    Some(Bone::Finger(finger, segment))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn role(name: &str) -> Option<(Bone, Side)> {
        role_of(name).map(|(r, _)| (r.bone, r.side))
    }

    #[test]
    fn the_common_naming_schemes_read_alike() {
        let left_forearm = Some((Bone::LowerArm, Side::Left));
        for name in [
            "mixamorig:LeftForeArm",
            "LeftForeArm",
            "LeftLowerArm",
            "J_Bip_L_LowerArm",
            "lowerarm_l",
            "b_l_forearm",
            "Armature|forearm.L",
            "L_ForeArm",
        ] {
            assert_eq!(role(name), left_forearm, "{name}");
        }
        assert_eq!(role("RightUpLeg"), Some((Bone::UpperLeg, Side::Right)));
        assert_eq!(role("thigh_r"), Some((Bone::UpperLeg, Side::Right)));
        assert_eq!(role("J_Bip_C_Hips"), Some((Bone::Hips, Side::Centre)));
        assert_eq!(role("mixamorig:Spine2"), Some((Bone::Spine, Side::Centre)));
        assert_eq!(role("spine_03"), Some((Bone::Spine, Side::Centre)));
        assert_eq!(role("UpperChest"), Some((Bone::Spine, Side::Centre)));
        assert_eq!(role("b_neck0"), Some((Bone::Neck, Side::Centre)));
    }

    #[test]
    fn fingers_read_by_segment() {
        let middle2 = Some((Bone::Finger(Finger::Middle, 2), Side::Left));
        for name in [
            "mixamorig:LeftHandMiddle2",
            "LeftMiddleIntermediate",
            "b_l_middle2",
            "middle_02_l",
        ] {
            assert_eq!(role(name), middle2, "{name}");
        }
        assert_eq!(
            role("RightLittleDistal"),
            Some((Bone::Finger(Finger::Little, 3), Side::Right))
        );
        assert_eq!(
            role("b_r_thumb0"),
            Some((Bone::Finger(Finger::Thumb, 0), Side::Right))
        );
        assert_eq!(role("mixamorig:LeftHandThumb4"), None);
    }

    #[test]
    fn helper_joints_are_not_bones() {
        for name in [
            "b_l_arm_twist",
            "b_r_wrist_twist",
            "mixamorig:HeadTop_End",
            "body_world",
            "p_l_scap",
            "b_head_null",
            "b_tongue2",
        ] {
            assert_eq!(role(name), None, "{name}");
        }
    }

    #[test]
    fn root_is_the_hips_only_as_a_fallback() {
        assert_eq!(role_of("b_root").map(|(_, c)| c), Some(Certainty::Fallback));
        assert_eq!(role_of("pelvis").map(|(_, c)| c), Some(Certainty::Named));
    }
}
