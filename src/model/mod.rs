//! The trained model: a validated bundle ([`bundle`]), its three ONNX graphs
//! planned by tract for the batch sizes served ([`graphs`]), and the decoding
//! that turns latents into a smooth pose stream ([`decode`]).
//!
//! [`Model`] is loaded once and shared read-only; each inference thread makes
//! its own [`Inference`] (tract states are per thread) to run batches.

pub mod bundle;
pub mod decode;
pub mod graphs;

use std::path::{Path, PathBuf};
use std::sync::Arc;

pub use bundle::Bundle;
use graphs::{Graph, GraphRunner};

use crate::error::DisplayPath;

/// Batch sizes planned when none are asked for: powers of two up to 128.
pub const DEFAULT_BATCH_SIZES: [usize; 8] = [1, 2, 4, 8, 16, 32, 64, 128];

/// Where the default model is looked for, in order: `models/default` beside
/// the binary (an installed recell), then in the source tree it was built
/// from.
pub fn default_bundle_candidates() -> Vec<PathBuf> {
    crate::install::candidates("models/default")
}

/// The first default bundle folder that holds a bundle.json.
pub fn default_bundle_dir() -> Result<PathBuf, ModelError> {
    let candidates = default_bundle_candidates();
    candidates
        .iter()
        .find(|dir| dir.join("bundle.json").is_file())
        .cloned()
        .ok_or_else(|| {
            let tried: Vec<String> = candidates.iter().map(|c| c.display().to_string()).collect();
            ModelError::bundle(
                Path::new("default"),
                format!(
                    "not found (looked in {}); name one with --bundle",
                    tried.join(", ")
                ),
            )
        })
}

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("model bundle {dir}: {message}")]
    Bundle { dir: DisplayPath, message: String },
    #[error("{file}: {message}")]
    Graph { file: DisplayPath, message: String },
    #[error("running the {graph} graph failed: {message}")]
    Run {
        graph: &'static str,
        message: String,
    },
}

impl ModelError {
    pub fn bundle(dir: &Path, message: impl Into<String>) -> Self {
        Self::Bundle {
            dir: dir.into(),
            message: message.into(),
        }
    }

    pub fn graph(file: &Path, message: impl Into<String>) -> Self {
        Self::Graph {
            file: file.into(),
            message: message.into(),
        }
    }

    pub fn run(graph: &'static str, error: impl std::fmt::Display) -> Self {
        Self::Run {
            graph,
            message: format!("{error:#}"),
        }
    }
}

/// A loaded bundle, ready to run.
#[derive(Debug)]
pub struct Model {
    pub bundle: Bundle,
    frame_encoder: Arc<Graph>,
    step: Arc<Graph>,
    decoder: Arc<Graph>,
    /// The encoding of an all-zero frame: what every frame before the start
    /// and after the end of a recording encodes to.
    padding_encoding: Vec<f32>,
}

impl Model {
    /// Loads and checks the bundle in `dir`, planning each graph for every
    /// size in `batch_sizes`.
    pub fn load(dir: &Path, batch_sizes: &[usize]) -> Result<Model, ModelError> {
        let mut sizes = batch_sizes.to_vec();
        sizes.sort_unstable();
        sizes.dedup();
        if sizes.is_empty() || sizes[0] == 0 {
            return Err(ModelError::bundle(
                dir,
                format!("batch sizes must be one or more positive numbers, not {batch_sizes:?}"),
            ));
        }
        let bundle = Bundle::load(dir)?;
        let graphs = &bundle.graphs;
        let load =
            |name, spec| Graph::load(name, &bundle.graph_path(spec), spec, &sizes).map(Arc::new);
        let frame_encoder = load("frame_encoder", &graphs.frame_encoder)?;
        let step = load("step", &graphs.step)?;
        let decoder = load("decoder", &graphs.decoder)?;
        let mut model = Model {
            padding_encoding: Vec::new(),
            bundle,
            frame_encoder,
            step,
            decoder,
        };
        let zero_frame = vec![0.0; model.bundle.input.width];
        let mut encoding = Vec::new();
        model.inference()?.encode(&zero_frame, 1, &mut encoding)?;
        model.padding_encoding = encoding;
        Ok(model)
    }

    pub fn padding_encoding(&self) -> &[f32] {
        &self.padding_encoding
    }

    /// The batch sizes planned, ascending.
    pub fn batch_sizes(&self) -> Vec<usize> {
        self.step.batch_sizes().collect()
    }

    /// Runners for one thread.
    pub fn inference(&self) -> Result<Inference, ModelError> {
        Ok(Inference {
            frame_encoder: self.frame_encoder.runner()?,
            step: self.step.runner()?,
            decoder: self.decoder.runner()?,
        })
    }
}

/// The three graphs, runnable on one thread. Every call takes `rows` rows
/// (batch entries) and appends `rows` result rows to `out`; rows never affect
/// each other.
pub struct Inference {
    frame_encoder: GraphRunner,
    step: GraphRunner,
    decoder: GraphRunner,
}

impl Inference {
    /// Feature frames -> their encodings.
    pub fn encode(
        &mut self,
        frames: &[f32],
        rows: usize,
        out: &mut Vec<f32>,
    ) -> Result<(), ModelError> {
        self.frame_encoder.run(&[frames], rows, out)
    }

    /// Windows of encodings (past, future reversed) and previous latents ->
    /// the next latents.
    pub fn step(
        &mut self,
        past: &[f32],
        future_reversed: &[f32],
        previous: &[f32],
        rows: usize,
        out: &mut Vec<f32>,
    ) -> Result<(), ModelError> {
        self.step.run(&[past, future_reversed, previous], rows, out)
    }

    /// Latents -> their stacked poses in [0, 1].
    pub fn decode(
        &mut self,
        latents: &[f32],
        rows: usize,
        out: &mut Vec<f32>,
    ) -> Result<(), ModelError> {
        self.decoder.run(&[latents], rows, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::filler as noise;
    use std::sync::OnceLock;

    pub(crate) fn default_model() -> &'static Model {
        static MODEL: OnceLock<Model> = OnceLock::new();
        MODEL.get_or_init(|| Model::load(Path::new("models/default"), &[1, 8, 32]).unwrap())
    }

    #[test]
    fn every_row_gets_the_same_result_at_every_batch_size() {
        let model = default_model();
        let b = &model.bundle;
        let mut inference = model.inference().unwrap();
        let rows = 37;
        let window = (b.past + 1) * b.encoding.past;
        assert_eq!(window, (b.future + 1) * b.encoding.future);
        let past = noise(rows * window, 1);
        let future = noise(rows * window, 2);
        let previous = noise(rows * b.latent_size, 3);
        let mut together = Vec::new();
        inference
            .step(&past, &future, &previous, rows, &mut together)
            .unwrap();
        for row in [0, 5, 36] {
            let mut alone = Vec::new();
            let take = |v: &[f32], n: usize| v[row * n..(row + 1) * n].to_vec();
            inference
                .step(
                    &take(&past, window),
                    &take(&future, window),
                    &take(&previous, b.latent_size),
                    1,
                    &mut alone,
                )
                .unwrap();
            assert_eq!(alone, take(&together, b.latent_size), "row {row}");
        }
    }

    /// tract's GRU op would carry its hidden state into the next call on a
    /// reused state; with the reset, a call depends on its inputs alone.
    /// (The default bundle's step has its recurrence written out, so this
    /// uses a small graph with a native GRU node: tests/data/graphs/gru.onnx,
    /// made by training/recell_train/golden_gru.py.)
    #[test]
    fn the_same_input_twice_on_one_state_gives_the_same_output() {
        use bundle::{Dim, GraphSpec, TensorSpec};
        let tensor = |name: &str, dims: &[usize]| TensorSpec {
            name: name.into(),
            shape: std::iter::once(Dim::Symbol("batch".into()))
                .chain(dims.iter().map(|&d| Dim::Size(d)))
                .collect(),
        };
        let spec = GraphSpec {
            file: "gru.onnx".into(),
            inputs: vec![tensor("x", &[5, 4])],
            outputs: vec![tensor("h", &[8])],
        };
        let path = Path::new("tests/data/graphs/gru.onnx");
        let graph = Arc::new(Graph::load("gru", path, &spec, &[1, 4]).unwrap());
        let mut runner = graph.runner().unwrap();
        let x = noise(3 * 5 * 4, 11);
        let (mut first, mut second) = (Vec::new(), Vec::new());
        runner.run(&[&x], 3, &mut first).unwrap();
        runner.run(&[&x], 3, &mut second).unwrap();
        assert!(first.iter().any(|&v| v != 0.0));
        assert_eq!(first, second);
    }
}
