//! The rigs a session's poses may be retargeted onto: those the server was
//! started with (`--target NAME=RIG[,MAP]`), which `start` names, and
//! skeletons a client sends in `start` itself (`{"skeleton": ..., "map": ...}`),
//! checked against `--max-target-joints`. Either way a session gets one
//! shared, ready retargeter or a `bad_start` message naming what was wrong.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use serde::Deserialize;
use serde_json::{Value, json};

use super::ServerConfig;
use crate::motion::Skeleton;
use crate::motion::retarget::{JointMap, Retargeter};

/// One `--target NAME=RIG[,MAP]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TargetFile {
    pub name: String,
    pub rig: PathBuf,
    pub map: Option<PathBuf>,
}

impl TargetFile {
    /// The rigs shipped in models/rigs (beside the binary, else in the source
    /// tree): its BVH and glTF files, each named by its file name without the
    /// extension.
    pub fn shipped() -> Vec<TargetFile> {
        let Some(dir) = crate::install::candidates("models/rigs")
            .into_iter()
            .find(|dir| dir.is_dir())
        else {
            return Vec::new();
        };
        let mut rigs: Vec<TargetFile> = std::fs::read_dir(&dir)
            .into_iter()
            .flatten()
            .flatten()
            .map(|entry| entry.path())
            .filter(|path| {
                let extension = path.extension().and_then(|e| e.to_str());
                matches!(extension, Some("bvh" | "glb" | "gltf"))
            })
            .filter_map(|rig| {
                let name = rig.file_stem()?.to_str()?.to_string();
                Some(TargetFile {
                    name,
                    rig,
                    map: None,
                })
            })
            .collect();
        rigs.sort_by(|a, b| a.name.cmp(&b.name));
        rigs
    }

    /// Parses `NAME=RIG` or `NAME=RIG,MAP`; names are letters, digits, `-`
    /// and `_`.
    pub fn parse(text: &str) -> Result<Self, String> {
        let (name, files) = text
            .split_once('=')
            .ok_or_else(|| format!("'{text}' is not NAME=RIG or NAME=RIG,MAP"))?;
        super::models::check_name("target", name)?;
        let (rig, map) = match files.split_once(',') {
            Some((rig, map)) => (rig, Some(PathBuf::from(map))),
            None => (files, None),
        };
        if rig.is_empty() {
            return Err(format!("target '{name}' names no rig file"));
        }
        Ok(Self {
            name: name.to_string(),
            rig: PathBuf::from(rig),
            map,
        })
    }
}

/// A session's target, resolved.
#[derive(Debug, Clone)]
pub struct Target {
    /// The server target's name, or `inline` for one sent in `start`.
    pub name: String,
    pub retargeter: Arc<Retargeter>,
}

pub struct Targets {
    source: Skeleton,
    named: BTreeMap<String, Arc<Retargeter>>,
    max_joints: usize,
}

/// The object form of `start.target`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct InlineTarget {
    skeleton: Value,
    #[serde(default)]
    map: Option<Value>,
}

impl Targets {
    /// The targets of a server configuration: its `--target` rigs, or
    /// without any, the shipped ones.
    pub fn configured(source: &Skeleton, config: &ServerConfig) -> anyhow::Result<Self> {
        let files = match config.targets.is_empty() {
            true => TargetFile::shipped(),
            false => config.targets.clone(),
        };
        Self::load(source, &files, config.limits.max_target_joints)
    }

    /// Loads every `--target` file onto the model's `source` skeleton.
    pub fn load(
        source: &Skeleton,
        files: &[TargetFile],
        max_joints: usize,
    ) -> anyhow::Result<Self> {
        let mut named = BTreeMap::new();
        for file in files {
            let retargeter = Retargeter::load(source, &file.rig, file.map.as_deref())
                .with_context(|| format!("--target {}", file.name))?;
            if named
                .insert(file.name.clone(), Arc::new(retargeter))
                .is_some()
            {
                anyhow::bail!("--target {} is given twice", file.name);
            }
        }
        Ok(Self {
            source: source.clone(),
            named,
            max_joints,
        })
    }

    /// The target `start.target` asks for: a server target's name, or an
    /// object with a skeleton (the form of `ready.skeleton`) and an optional
    /// joint map. The error is the `bad_start` message.
    pub fn resolve(&self, spec: &Value) -> Result<Target, String> {
        match spec {
            Value::String(name) => self.named(name),
            Value::Object(_) => self.inline(spec).map_err(|e| format!("`target`: {e}")),
            other => Err(format!(
                "`target` must be the name of a server target or an object \
                 {{\"skeleton\": ..., \"map\": ...}}, not {other}"
            )),
        }
    }

    fn named(&self, name: &str) -> Result<Target, String> {
        match self.named.get(name) {
            Some(retargeter) => Ok(Target {
                name: name.to_string(),
                retargeter: retargeter.clone(),
            }),
            None if self.named.is_empty() => Err(format!(
                "`target` '{name}': this server has no named targets (it is started with \
                 --target NAME=RIG for that); send the skeleton itself instead"
            )),
            None => Err(format!(
                "`target` '{name}' is not a target of this server; it has {}",
                self.names().collect::<Vec<_>>().join(", ")
            )),
        }
    }

    fn inline(&self, spec: &Value) -> Result<Target, String> {
        let inline: InlineTarget = serde_path_to_error::deserialize(spec).map_err(|e| {
            let path = e.path().to_string();
            match path.as_str() {
                "." => e.into_inner().to_string(),
                _ => format!("at `{path}`: {}", e.into_inner()),
            }
        })?;
        let joints = inline
            .skeleton
            .get("joints")
            .and_then(Value::as_array)
            .map_or(0, Vec::len);
        if joints > self.max_joints {
            return Err(format!(
                "the skeleton has {joints} joints; this server takes at most {} \
                 (--max-target-joints)",
                self.max_joints
            ));
        }
        let skeleton = Skeleton::from_json(&inline.skeleton.to_string())
            .map_err(|e| format!("skeleton: {}", e.message))?;
        let map = match &inline.map {
            Some(map) => JointMap::from_json(&map.to_string(), &self.source, &skeleton),
            None => JointMap::automatic(&self.source, &skeleton),
        }
        .map_err(|e| e.to_string())?;
        let retargeter =
            Retargeter::new(&self.source, &skeleton, &map).map_err(|e| e.to_string())?;
        Ok(Target {
            name: "inline".to_string(),
            retargeter: Arc::new(retargeter),
        })
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.named.keys().map(String::as_str)
    }

    /// The `targets` list of `/v1/model`.
    pub fn describe(&self) -> Value {
        self.named
            .iter()
            .map(|(name, r)| json!({"name": name, "joints": r.target().joints().len()}))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn genea() -> Skeleton {
        crate::motion::load_skeleton(Path::new("../shared/reference/genea2022-skeleton.json"))
            .unwrap()
    }

    fn targets(max_joints: usize) -> Targets {
        let files = [TargetFile::parse("unity=models/rigs/unity-apose.bvh").unwrap()];
        Targets::load(&genea(), &files, max_joints).unwrap()
    }

    #[test]
    fn target_flags_parse_with_and_without_a_map() {
        let plain = TargetFile::parse("mixamo=rigs/m.bvh").unwrap();
        assert_eq!((plain.name.as_str(), plain.map), ("mixamo", None));
        let mapped = TargetFile::parse("a_1=r.bvh,m.json").unwrap();
        assert_eq!(mapped.rig, Path::new("r.bvh"));
        assert_eq!(mapped.map.as_deref(), Some(Path::new("m.json")));
        assert!(TargetFile::parse("r.bvh").unwrap_err().contains("NAME=RIG"));
        assert!(
            TargetFile::parse("a b=r.bvh")
                .unwrap_err()
                .contains("'a b'")
        );
        assert!(TargetFile::parse("a=").unwrap_err().contains("no rig"));
    }

    #[test]
    fn named_and_inline_targets_resolve() {
        let targets = targets(256);
        assert_eq!(targets.resolve(&json!("unity")).unwrap().name, "unity");
        let skeleton = targets.named["unity"].target().to_json();
        let inline = targets.resolve(&json!({"skeleton": skeleton})).unwrap();
        assert_eq!(inline.name, "inline");
        assert_eq!(inline.retargeter.target().joints().len(), 55);
    }

    #[test]
    fn bad_targets_say_what_is_wrong() {
        let targets = targets(54);
        let error = |spec: Value| targets.resolve(&spec).unwrap_err();
        assert!(error(json!("mixamo")).contains("it has unity"));
        assert!(error(json!(7)).contains("not 7"));
        assert!(
            error(json!({"skeleton": {"joints": []}, "extra": 1}))
                .contains("unknown field `extra`")
        );
        let skeleton = targets.named["unity"].target().to_json();
        assert!(
            error(json!({"skeleton": skeleton}))
                .contains("55 joints; this server takes at most 54")
        );
        let message = error(json!({"skeleton": {"joints": []}}));
        assert!(
            message.contains("skeleton: the skeleton has no joints"),
            "{message}"
        );
        let at_the_limit = Targets {
            max_joints: 55,
            ..targets
        };
        assert!(at_the_limit.resolve(&json!({"skeleton": skeleton})).is_ok());
    }
}
