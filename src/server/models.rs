//! The models a server serves: the bundles of `--bundle NAME=DIR` (the first
//! is the default), or without the flag those shipped in `models/`. Each
//! model has its own engine threads, so sessions of different models never
//! share a batch, and its own targets (a retargeter maps from the skeleton
//! of one model). `start.model` picks one by name; `/v1/model` lists them.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use serde_json::{Value, json};

use super::ServerConfig;
use super::protocol::PROTOCOL;
use super::targets::Targets;
use crate::engine::{Engine, EngineOptions};
use crate::model::{Model, default_bundle_dir};
use crate::stream::RotationFormat;

/// One `--bundle [NAME=]DIR`: without a name, the model is served under the
/// name in its bundle.json.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BundleDir {
    pub name: Option<String>,
    pub dir: PathBuf,
}

impl BundleDir {
    /// Parses `DIR` or `NAME=DIR`; names are letters, digits, `-` and `_`.
    pub fn parse(text: &str) -> Result<Self, String> {
        let (name, dir) = match text.split_once('=') {
            Some((name, dir)) => {
                check_name("model", name)?;
                (Some(name.to_string()), dir)
            }
            None => (None, text),
        };
        if dir.is_empty() {
            return Err(format!("'{text}' names no bundle folder"));
        }
        Ok(Self {
            name,
            dir: PathBuf::from(dir),
        })
    }

    /// The bundles shipped in models/ (beside the binary, else in the source
    /// tree): the default model first, then every other folder with a
    /// bundle.json, by name.
    pub fn shipped() -> anyhow::Result<Vec<BundleDir>> {
        let default = default_bundle_dir()?;
        let mut others: Vec<PathBuf> = default
            .parent()
            .and_then(|models| std::fs::read_dir(models).ok())
            .into_iter()
            .flatten()
            .flatten()
            .map(|entry| entry.path())
            .filter(|dir| dir != &default && dir.join("bundle.json").is_file())
            .collect();
        others.sort();
        let named = |dir: PathBuf| BundleDir {
            name: dir.file_name().map(|n| n.to_string_lossy().into_owned()),
            dir,
        };
        Ok(std::iter::once(default).chain(others).map(named).collect())
    }

    /// The `--bundle` folders of a configuration, or the shipped ones.
    pub fn configured(config: &ServerConfig) -> anyhow::Result<Vec<BundleDir>> {
        match config.bundles.is_empty() {
            true => Self::shipped(),
            false => Ok(config.bundles.clone()),
        }
    }
}

/// Server names (of models and targets) are letters, digits, `-` and `_`.
pub fn check_name(kind: &str, name: &str) -> Result<(), String> {
    let well_named = !name.is_empty()
        && (name.chars()).all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
    match well_named {
        true => Ok(()),
        false => Err(format!(
            "{kind} name '{name}' must be letters, digits, '-' or '_'"
        )),
    }
}

/// A loaded model and the name a server gives it.
#[derive(Clone)]
pub struct NamedModel {
    pub name: String,
    pub model: Arc<Model>,
}

impl NamedModel {
    /// Loads the bundle of `bundle` for the batch sizes the server plans.
    pub fn load(bundle: &BundleDir, batch_sizes: &[usize]) -> anyhow::Result<Self> {
        let model = Model::load(&bundle.dir, batch_sizes)?;
        let name = bundle.name.clone().unwrap_or(model.bundle.name.clone());
        check_name("model", &name)
            .map_err(|problem| anyhow::anyhow!("{}: {problem}", bundle.dir.display()))?;
        Ok(Self {
            name,
            model: Arc::new(model),
        })
    }
}

/// A model under its own name: `bundle.json`'s.
impl From<Arc<Model>> for NamedModel {
    fn from(model: Arc<Model>) -> Self {
        Self {
            name: model.bundle.name.clone(),
            model,
        }
    }
}

/// One model being served.
pub struct Served {
    pub name: String,
    pub model: Arc<Model>,
    pub engine: Engine,
    pub targets: Targets,
    /// The skeleton of `ready` (for sessions with no target).
    pub skeleton: Value,
    /// This model's entry in `/v1/model`.
    description: Value,
}

/// Every model being served, the default first.
pub struct Models {
    served: Vec<Served>,
    /// The `/v1/model` document.
    document: String,
}

impl Models {
    /// Starts an engine for each model and loads the targets onto each.
    pub fn start(
        models: Vec<NamedModel>,
        config: &ServerConfig,
        options: &EngineOptions,
    ) -> anyhow::Result<Self> {
        anyhow::ensure!(!models.is_empty(), "the server has no model to serve");
        let mut served: Vec<Served> = Vec::with_capacity(models.len());
        for NamedModel { name, model } in models {
            if served.iter().any(|s| s.name == name) {
                anyhow::bail!("--bundle: two models are named '{name}'");
            }
            let targets = Targets::configured(&model.bundle.skeleton, config)
                .with_context(|| format!("model '{name}'"))?;
            let engine = Engine::with_options(model.clone(), options.clone())?;
            let skeleton = model.bundle.skeleton.to_json();
            let description = describe(&name, &model, &targets, &skeleton);
            served.push(Served {
                name,
                model,
                engine,
                targets,
                skeleton,
                description,
            });
        }
        let document = document(&served);
        Ok(Self { served, document })
    }

    pub fn default_model(&self) -> &Served {
        &self.served[0]
    }

    pub fn iter(&self) -> impl Iterator<Item = &Served> {
        self.served.iter()
    }

    /// The model `start.model` names (none: the default). The error is the
    /// `bad_start` message.
    pub fn resolve(&self, name: Option<&str>) -> Result<&Served, String> {
        let Some(name) = name else {
            return Ok(self.default_model());
        };
        self.served.iter().find(|s| s.name == name).ok_or_else(|| {
            let names: Vec<&str> = self.served.iter().map(|s| s.name.as_str()).collect();
            format!(
                "`model` '{name}' is not a model of this server; it has {}",
                names.join(", ")
            )
        })
    }

    /// The `/v1/model` document.
    pub fn description(&self) -> &str {
        &self.document
    }
}

/// The default model's description, and every model's (the default's
/// first) under `models`.
fn document(served: &[Served]) -> String {
    let default = &served[0];
    let mut document = default.description.clone();
    document["default_model"] = json!(default.name);
    document["models"] = served.iter().map(|s| s.description.clone()).collect();
    document.to_string()
}

fn describe(name: &str, model: &Model, targets: &Targets, skeleton: &Value) -> Value {
    let bundle = &model.bundle;
    let Value::Object(fields) = json!({
        "name": name,
        "bundle_name": bundle.name,
        "protocol": PROTOCOL,
        "model_sample_rate": bundle.audio.sample_rate,
        "vocabulary": bundle.vocabulary.symbols(),
        "rotation_formats": RotationFormat::ALL.map(RotationFormat::name),
        "skeleton": skeleton,
        "targets": targets.describe(),
        "provenance": bundle.provenance,
        "metrics": bundle.metrics,
    }) else {
        unreachable!("json! of an object literal is an object")
    };
    let mut description = bundle.timing();
    description.extend(fields);
    Value::Object(description)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn bundle_flags_parse_with_and_without_a_name() {
        let plain = BundleDir::parse("models/default").unwrap();
        assert_eq!(
            (plain.name, plain.dir),
            (None, PathBuf::from("models/default"))
        );
        let named = BundleDir::parse("live=models/low-latency").unwrap();
        assert_eq!(named.name.as_deref(), Some("live"));
        assert_eq!(named.dir, Path::new("models/low-latency"));
        assert!(
            BundleDir::parse("a b=models/x")
                .unwrap_err()
                .contains("model name 'a b'")
        );
        assert!(
            BundleDir::parse("live=")
                .unwrap_err()
                .contains("no bundle folder")
        );
        assert!(
            BundleDir::parse("=x")
                .unwrap_err()
                .contains("model name ''")
        );
    }

    #[test]
    fn the_shipped_bundles_start_with_the_default() {
        let shipped = BundleDir::shipped().unwrap();
        let names: Vec<_> = shipped.iter().map(|b| b.name.as_deref().unwrap()).collect();
        assert_eq!(names, ["default", "low-latency"]);
        assert!(shipped.iter().all(|b| b.dir.join("bundle.json").is_file()));
    }
}
