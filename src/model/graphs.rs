//! The bundle's ONNX graphs as tract plans: one optimised plan per batch size
//! served (tract plans are fastest with every dimension known), checked
//! against the tensors bundle.json declares.
//!
//! A tract state that is reused keeps each GRU's hidden state from its
//! previous call (tract's `GruSeq` defaults to carrying it, as a streaming
//! `Scan` would). Our graphs are pure functions of their inputs, so every GRU
//! op is switched to `reset_every_turn` after optimisation; states are then
//! reused call after call without leaking one call's sessions into the next.

use std::path::Path;
use std::sync::Arc;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::gru_seq::GruSeq;

use super::ModelError;
use super::bundle::{Dim, GraphSpec};

/// One graph, planned for each batch size served.
#[derive(Debug)]
pub struct Graph {
    name: &'static str,
    /// Each input's shape without the batch axis, and its element count, in
    /// spec order.
    input_shapes: Vec<Vec<usize>>,
    input_rows: Vec<usize>,
    /// Where each spec input sits among the ONNX graph's inputs.
    input_order: Vec<usize>,
    output_row: usize,
    plans: Vec<Plan>,
}

#[derive(Debug)]
struct Plan {
    batch: usize,
    runnable: Arc<TypedRunnableModel>,
}

fn row_shape(shape: &[Dim], batch: usize) -> Vec<usize> {
    std::iter::once(batch)
        .chain(shape[1..].iter().map(|d| match d {
            Dim::Size(n) => *n,
            Dim::Symbol(_) => 1,
        }))
        .collect()
}

impl Graph {
    /// Loads `path` and plans it for every size in `batches` (ascending).
    pub fn load(
        name: &'static str,
        path: &Path,
        spec: &GraphSpec,
        batches: &[usize],
    ) -> Result<Graph, ModelError> {
        let fail = |message: String| ModelError::graph(path, message);
        let model = tract_onnx::onnx()
            .model_for_path(path)
            .map_err(|e| fail(format!("cannot load this ONNX file: {e:#}")))?;
        let input_order = input_order(&model, spec).map_err(fail)?;
        let plans = batches
            .iter()
            .map(|&batch| plan(&model, spec, &input_order, batch).map_err(fail))
            .collect::<Result<Vec<_>, _>>()?;
        let input_shapes: Vec<Vec<usize>> = spec
            .inputs
            .iter()
            .map(|t| row_shape(&t.shape, 1)[1..].to_vec())
            .collect();
        Ok(Graph {
            name,
            input_rows: input_shapes.iter().map(|s| s.iter().product()).collect(),
            input_shapes,
            input_order,
            output_row: row_shape(&spec.outputs[0].shape, 1).iter().product(),
            plans,
        })
    }

    pub fn name(&self) -> &'static str {
        self.name
    }

    /// Elements of one output row.
    pub fn output_row(&self) -> usize {
        self.output_row
    }

    /// The batch sizes planned, ascending.
    pub fn batch_sizes(&self) -> impl Iterator<Item = usize> + '_ {
        self.plans.iter().map(|p| p.batch)
    }

    /// A state per plan, for one thread to run this graph with.
    pub fn runner(self: &Arc<Self>) -> Result<GraphRunner, ModelError> {
        let fail = |e| ModelError::run(self.name, e);
        let states = self
            .plans
            .iter()
            .map(|p| TypedSimpleState::new(&p.runnable))
            .collect::<TractResult<Vec<_>>>()
            .map_err(fail)?;
        let inputs = self
            .plans
            .iter()
            .map(|plan| {
                self.input_shapes
                    .iter()
                    .map(|shape| {
                        let shape = [&[plan.batch][..], shape].concat();
                        Tensor::zero::<f32>(&shape).map(Arc::new)
                    })
                    .collect::<TractResult<Vec<_>>>()
            })
            .collect::<TractResult<Vec<_>>>()
            .map_err(fail)?;
        Ok(GraphRunner {
            graph: self.clone(),
            states,
            inputs,
        })
    }
}

/// Maps the spec's inputs to the ONNX graph's, by name, and checks that the
/// graph has no other inputs.
fn input_order(model: &InferenceModel, spec: &GraphSpec) -> Result<Vec<usize>, String> {
    let graph_names: Vec<String> = model
        .input_outlets()
        .map_err(|e| e.to_string())?
        .iter()
        .map(|o| model.node(o.node).name.clone())
        .collect();
    let declared: Vec<&str> = spec.inputs.iter().map(|t| t.name.as_str()).collect();
    if graph_names.len() != declared.len() {
        return Err(format!(
            "the graph's inputs are {graph_names:?}, bundle.json declares {declared:?}"
        ));
    }
    declared
        .iter()
        .map(|name| {
            graph_names.iter().position(|g| g == name).ok_or_else(|| {
                format!("the graph has no input {name:?} (its inputs: {graph_names:?})")
            })
        })
        .collect()
}

fn plan(
    model: &InferenceModel,
    spec: &GraphSpec,
    input_order: &[usize],
    batch: usize,
) -> Result<Plan, String> {
    let mut model = model.clone();
    for (tensor, &slot) in spec.inputs.iter().zip(input_order) {
        let fact = f32::fact(row_shape(&tensor.shape, batch));
        model
            .set_input_fact(slot, fact.into())
            .map_err(|e| format!("input {:?}: {e:#}", tensor.name))?;
    }
    let mut typed = model
        .into_optimized()
        .map_err(|e| format!("cannot optimise for batch {batch}: {e:#}"))?;
    let declared = row_shape(&spec.outputs[0].shape, batch);
    let outlets = typed.output_outlets().map_err(|e| e.to_string())?.to_vec();
    if outlets.len() != 1 {
        return Err(format!(
            "the graph has {} outputs, expected 1",
            outlets.len()
        ));
    }
    let fact = typed.outlet_fact(outlets[0]).map_err(|e| e.to_string())?;
    let shape: Option<Vec<usize>> = fact.shape.as_concrete().map(|s| s.to_vec());
    if shape.as_ref() != Some(&declared) {
        return Err(format!(
            "for batch {batch} the graph's output has shape {:?}, bundle.json declares {declared:?}",
            fact.shape
        ));
    }
    for node in typed.nodes_mut() {
        if let Some(gru) = node.op_as_mut::<GruSeq>() {
            gru.reset_every_turn = true;
        }
    }
    let runnable = typed
        .into_runnable()
        .map_err(|e| format!("cannot plan for batch {batch}: {e:#}"))?;
    Ok(Plan { batch, runnable })
}

/// Runs one graph on one thread, reusing a state and input tensors per
/// batch size: a call copies its rows into the plan's input tensors once and
/// allocates nothing else of its own.
pub struct GraphRunner {
    graph: Arc<Graph>,
    states: Vec<TypedSimpleState>,
    /// Per plan, one tensor per input, in spec order.
    inputs: Vec<Vec<Arc<Tensor>>>,
}

impl GraphRunner {
    /// Runs `rows` rows: `inputs[i]` holds `rows` rows of spec input i,
    /// concatenated. Appends `rows` output rows to `out`. Rows are split over
    /// the largest plan and the last group padded with zero rows up to the
    /// smallest plan that holds it; every row's result is its own.
    pub fn run(
        &mut self,
        inputs: &[&[f32]],
        rows: usize,
        out: &mut Vec<f32>,
    ) -> Result<(), ModelError> {
        let graph = self.graph.clone();
        assert!(
            inputs
                .iter()
                .zip(&graph.input_rows)
                .all(|(i, &r)| i.len() == rows * r),
            "every input holds {rows} rows"
        );
        let largest = graph.plans.last().expect("a graph has plans").batch;
        let mut done = 0;
        while done < rows {
            let group = (rows - done).min(largest);
            let plan = graph
                .plans
                .iter()
                .position(|p| p.batch >= group)
                .expect("the largest plan holds any group");
            self.run_group(plan, inputs, done..done + group, out)
                .map_err(|e| ModelError::run(graph.name, e))?;
            done += group;
        }
        Ok(())
    }

    fn run_group(
        &mut self,
        plan_index: usize,
        inputs: &[&[f32]],
        rows: std::ops::Range<usize>,
        out: &mut Vec<f32>,
    ) -> TractResult<()> {
        let graph = &self.graph;
        let mut values: TVec<TValue> = tvec![TValue::from(Tensor::default()); inputs.len()];
        for (index, input) in inputs.iter().enumerate() {
            let row = graph.input_rows[index];
            let slot = &mut self.inputs[plan_index][index];
            if Arc::get_mut(slot).is_none() {
                // tract still holds the previous call's input: start afresh.
                *slot = Arc::new(Tensor::zero::<f32>(slot.shape())?);
            }
            let tensor = Arc::get_mut(slot).expect("the only reference");
            let mut view = tensor.try_as_plain_ram_mut()?;
            let values_in = view.as_slice_mut::<f32>()?;
            let given = rows.len() * row;
            values_in[..given].copy_from_slice(&input[rows.start * row..rows.end * row]);
            values_in[given..].fill(0.0);
            values[graph.input_order[index]] = TValue::from_const(slot.clone());
        }
        let outputs = self.states[plan_index].run(values)?;
        let view = outputs[0].try_as_plain_ram()?;
        let values = view.as_slice::<f32>()?;
        out.extend_from_slice(&values[..rows.len() * graph.output_row]);
        Ok(())
    }
}
