//! The joint map: which source joint drives each target joint. It is found
//! automatically (same names first, then the humanoid bone each name stands
//! for, see `names`) or read from a JSON object of source joint name to target
//! joint name, and in both cases checked: every pair names real joints, no
//! target joint is driven twice, and the pairs keep the source's ancestry.

use std::collections::HashMap;

use super::RetargetError;
use super::names::{Certainty, Role, role_of};
use crate::motion::Skeleton;

/// For each target joint, the source joint that drives it, if any.
#[derive(Debug, Clone, PartialEq)]
pub struct JointMap {
    source_of: Vec<Option<usize>>,
}

impl JointMap {
    /// Pairs joints of the same name, then joints that name the same
    /// humanoid bone (chains such as the spine by their order along it).
    pub fn automatic(source: &Skeleton, target: &Skeleton) -> Result<Self, RetargetError> {
        let mut source_of: Vec<Option<usize>> = target
            .joints()
            .iter()
            .map(|j| source.joint_index(&j.name))
            .collect();
        let taken: Vec<usize> = source_of.iter().flatten().copied().collect();
        let source_roles = roles(source, |i| !taken.contains(&i));
        let target_roles = roles(target, |i| source_of[i].is_none());
        for (role, targets) in &target_roles {
            if let Some(sources) = source_roles.get(role) {
                for (t, s) in pair_chains(sources, targets) {
                    source_of[t] = Some(s);
                }
            }
        }
        Self::checked(source_of, source, target)
    }

    /// Reads `{"<source joint>": "<target joint>", ...}`; the joints it does
    /// not name stay unmapped.
    pub fn from_json(
        text: &str,
        source: &Skeleton,
        target: &Skeleton,
    ) -> Result<Self, RetargetError> {
        let pairs: serde_json::Map<String, serde_json::Value> = serde_json::from_str(text)
            .map_err(|e| RetargetError::Map(format!("line {}: {e}", e.line())))?;
        let mut source_of: Vec<Option<usize>> = vec![None; target.joints().len()];
        for (source_name, target_name) in &pairs {
            let s = source.joint_index(source_name).ok_or_else(|| {
                RetargetError::Map(format!(
                    "'{source_name}' is not a joint of the source skeleton"
                ))
            })?;
            let target_name = target_name.as_str().ok_or_else(|| {
                RetargetError::Map(format!(
                    "'{source_name}': the target joint must be a string, not {target_name}"
                ))
            })?;
            let t = target.joint_index(target_name).ok_or_else(|| {
                RetargetError::Map(format!(
                    "'{source_name}': '{target_name}' is not a joint of the target skeleton"
                ))
            })?;
            if let Some(other) = source_of[t] {
                return Err(RetargetError::Map(format!(
                    "target joint '{target_name}' is given twice (from '{}' and '{source_name}')",
                    source.joints()[other].name
                )));
            }
            source_of[t] = Some(s);
        }
        Self::checked(source_of, source, target)
    }

    fn checked(
        source_of: Vec<Option<usize>>,
        source: &Skeleton,
        target: &Skeleton,
    ) -> Result<Self, RetargetError> {
        if source_of.iter().all(Option::is_none) {
            return Err(RetargetError::NothingMapped);
        }
        let map = Self { source_of };
        map.check_ancestry(source, target)?;
        Ok(map)
    }

    /// A target joint below another mapped one must be driven by a source
    /// joint below that one's source: a map that crosses branches (a left hand
    /// under a right arm) would tear the figure apart.
    fn check_ancestry(&self, source: &Skeleton, target: &Skeleton) -> Result<(), RetargetError> {
        for (t, s) in self.pairs() {
            let Some(above) = self.mapped_ancestor(target, t) else {
                continue;
            };
            let above_source = self.source_of[above].expect("a mapped ancestor");
            if !is_ancestor(source, above_source, s) {
                let name = |sk: &Skeleton, i: usize| sk.joints()[i].name.clone();
                return Err(RetargetError::Map(format!(
                    "target joint '{}' (driven by '{}') lies below '{}' (driven by '{}'), \
                     but '{}' is not below '{}' in the source skeleton",
                    name(target, t),
                    name(source, s),
                    name(target, above),
                    name(source, above_source),
                    name(source, s),
                    name(source, above_source),
                )));
            }
        }
        Ok(())
    }

    /// The source joint driving target joint `t`.
    pub fn source_of(&self, t: usize) -> Option<usize> {
        self.source_of[t]
    }

    /// (target joint, source joint) for every mapped target joint.
    pub fn pairs(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        self.source_of
            .iter()
            .enumerate()
            .filter_map(|(t, s)| s.map(|s| (t, s)))
    }

    /// The nearest mapped joint above target joint `t`.
    pub fn mapped_ancestor(&self, target: &Skeleton, t: usize) -> Option<usize> {
        let mut at = target.joints()[t].parent;
        while let Some(joint) = at {
            if self.source_of[joint].is_some() {
                return Some(joint);
            }
            at = target.joints()[joint].parent;
        }
        None
    }
}

/// Whether `ancestor` is `joint` or lies above it.
pub fn is_ancestor(skeleton: &Skeleton, ancestor: usize, joint: usize) -> bool {
    let mut at = Some(joint);
    while let Some(j) = at {
        if j == ancestor {
            return true;
        }
        at = skeleton.joints()[j].parent;
    }
    false
}

/// The joints (among those `eligible`) of each role, in hierarchy order; a
/// role named for certain pushes out its fallbacks.
fn roles(skeleton: &Skeleton, eligible: impl Fn(usize) -> bool) -> HashMap<Role, Vec<usize>> {
    let mut found: HashMap<Role, (Certainty, Vec<usize>)> = HashMap::new();
    for (index, joint) in skeleton.joints().iter().enumerate() {
        let Some((role, certainty)) = role_of(&joint.name).filter(|_| eligible(index)) else {
            continue;
        };
        let entry = found.entry(role).or_insert((certainty, Vec::new()));
        if certainty > entry.0 {
            *entry = (certainty, Vec::new());
        }
        if certainty == entry.0 {
            entry.1.push(index);
        }
    }
    found
        .into_iter()
        .map(|(role, (_, joints))| (role, joints))
        .collect()
}

/// Pairs two chains of the same bone (four GENEA spine joints with three
/// Mixamo ones): ends with ends, the joints between by their relative place
/// along the longer chain. Returns (target, source) pairs.
fn pair_chains(sources: &[usize], targets: &[usize]) -> Vec<(usize, usize)> {
    let (short, long, target_is_short) = if targets.len() <= sources.len() {
        (targets, sources, true)
    } else {
        (sources, targets, false)
    };
    let last = |list: &[usize]| list.len() - 1;
    short
        .iter()
        .enumerate()
        .map(|(i, &joint)| {
            let along = if short.len() == 1 {
                0
            } else {
                (i * last(long) + last(short) / 2) / last(short)
            };
            let partner = long[along];
            if target_is_short {
                (joint, partner)
            } else {
                (partner, joint)
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chains_pair_ends_with_ends() {
        // Four source spine joints, three target ones.
        assert_eq!(
            pair_chains(&[1, 2, 3, 4], &[10, 11, 12]),
            [(10, 1), (11, 3), (12, 4)]
        );
        assert_eq!(pair_chains(&[1, 2], &[10, 11, 12]), [(10, 1), (12, 2)]);
        assert_eq!(pair_chains(&[1], &[10, 11]), [(10, 1)]);
        assert_eq!(
            pair_chains(&[1, 2, 3], &[10, 11, 12]),
            [(10, 1), (11, 2), (12, 3)]
        );
    }
}
