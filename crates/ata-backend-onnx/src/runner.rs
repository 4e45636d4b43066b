//! One ONNX Runtime session and what runs on it: predict, the attention probe, the warm-up.
//! A runner is owned by exactly one worker thread (`Session::run` takes `&mut self`).

use std::borrow::Cow;
use std::sync::Arc;

use ata_backend_core::{ActionChunk, BackendError, CameraAttention, Observation};
use ort::session::{HasSelectedOutputs, OutputSelector, RunOptions, Session, SessionInputValue};
use ort::value::Tensor;

use crate::contract::{ACTIONS_OUTPUT, ATTENTION_OUTPUT, Contract, ElementType, TensorInfo};
use crate::encode::{Feed, FeedData};

/// What a probe call asks for.
#[derive(Debug, Clone)]
pub(crate) struct ProbeTask {
    pub layer: u32,
    pub cameras: Vec<String>,
    pub per_head: bool,
}

pub(crate) struct Runner {
    session: Session,
    contract: Arc<Contract>,
    predict_options: RunOptions<HasSelectedOutputs>,
    probe_options: Option<RunOptions<HasSelectedOutputs>>,
}

fn internal(what: &str, e: impl std::fmt::Display) -> BackendError {
    BackendError::Internal(format!("onnx: {what}: {e}"))
}

/// The name, element type and shape of each of a session's inputs or outputs.
pub(crate) fn signature(outlets: &[ort::value::Outlet]) -> Vec<TensorInfo> {
    use ort::value::TensorElementType as T;
    outlets
        .iter()
        .map(|o| {
            let dtype = match o.dtype().tensor_type() {
                Some(T::Float32) => ElementType::Float32,
                Some(T::Int64) => ElementType::Int64,
                Some(T::Int32) => ElementType::Int32,
                _ => ElementType::Other(o.dtype().to_string()),
            };
            TensorInfo {
                name: o.name().to_string(),
                dtype,
                shape: o.dtype().tensor_shape().map(|s| s.to_vec()),
            }
        })
        .collect()
}

fn selected(name: &str) -> Result<RunOptions<HasSelectedOutputs>, String> {
    let options = RunOptions::new().map_err(|e| format!("creating run options: {e}"))?;
    Ok(options.with_outputs(OutputSelector::no_default().with(name)))
}

impl Runner {
    pub fn new(session: Session, contract: Arc<Contract>) -> Result<Self, String> {
        let predict_options = selected(ACTIONS_OUTPUT)?;
        let probe_options = match contract.attention {
            Some(_) => Some(selected(ATTENTION_OUTPUT)?),
            None => None,
        };
        Ok(Self { session, contract, predict_options, probe_options })
    }

    /// Runs the model on all-zero inputs and checks the outputs' actual shapes. Returns the
    /// attention output's `(heads, sequence)` if the model has one.
    pub fn warm_up(&mut self) -> Result<Option<(usize, usize)>, String> {
        let feeds = self.contract.zero_feeds();
        let (shape, values) = run(&mut self.session, feeds, &self.predict_options, ACTIONS_OUTPUT)
            .map_err(|e| format!("warm-up run: {e}"))?;
        self.actions(shape, values).map_err(|e| format!("warm-up run: {e}"))?;
        let Some(options) = &self.probe_options else { return Ok(None) };
        let feeds = self.contract.zero_feeds();
        let (shape, _) = run(&mut self.session, feeds, options, ATTENTION_OUTPUT)
            .map_err(|e| format!("warm-up run: {e}"))?;
        let (heads, seq) = self.attention_shape(&shape).map_err(|e| format!("warm-up run: {e}"))?;
        Ok(Some((heads, seq)))
    }

    pub fn predict(&mut self, obs: &Observation) -> Result<ActionChunk, BackendError> {
        let feeds = self.contract.encode(obs)?;
        let (shape, values) = run(&mut self.session, feeds, &self.predict_options, ACTIONS_OUTPUT)?;
        self.actions(shape, values)
    }

    fn actions(&self, shape: Vec<i64>, values: Vec<f32>) -> Result<ActionChunk, BackendError> {
        let (h, d) = (self.contract.action_horizon, self.contract.action_dim);
        let ok = match shape.as_slice() {
            [1, a, b] | [a, b] => (*a, *b) == (i64::from(h), i64::from(d)),
            _ => false,
        };
        if !ok || values.len() != h as usize * d as usize {
            return Err(internal(
                ACTIONS_OUTPUT,
                format!(
                    "output shape {shape:?}, expected [1, {h}, {d}] (ata.action_horizon, ata.action_dim)"
                ),
            ));
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(internal(ACTIONS_OUTPUT, format!("value {i} is {}", values[i])));
        }
        Ok(ActionChunk { horizon: h, dim: d, values })
    }

    fn attention_shape(&self, shape: &[i64]) -> Result<(usize, usize), BackendError> {
        let layers = self.contract.attention.as_ref().map_or(0, |a| a.layers.len());
        let dims: Vec<usize> = shape.iter().map(|d| usize::try_from(*d).unwrap_or(0)).collect();
        let [1, l, heads, seq] = dims.as_slice() else {
            return Err(internal(
                ATTENTION_OUTPUT,
                format!("output shape {shape:?}, expected [1, {layers}, heads, sequence]"),
            ));
        };
        if *l != layers || *heads == 0 {
            return Err(internal(
                ATTENTION_OUTPUT,
                format!(
                    "output shape {shape:?}, expected [1, {layers}, heads, sequence] (ata.attention_layers)"
                ),
            ));
        }
        if let Some(c) = self.contract.cameras.iter().find(|c| c.token_end() > *seq as u64) {
            return Err(internal(
                ATTENTION_OUTPUT,
                format!(
                    "sequence is {seq} but camera {:?}'s image tokens are {}..{} (ata.camera.{}.token_offset)",
                    c.name,
                    c.token_offset,
                    c.token_end(),
                    c.name
                ),
            ));
        }
        Ok((*heads, *seq))
    }

    /// The last query token's attention over each requested camera's image tokens at
    /// `task.layer`: per head, or averaged over heads.
    pub fn probe(
        &mut self,
        obs: &Observation,
        task: &ProbeTask,
    ) -> Result<Vec<CameraAttention>, BackendError> {
        let (Some(attention), Some(options)) = (&self.contract.attention, &self.probe_options)
        else {
            return Err(BackendError::Unsupported(
                "attention: the model has no attention output".into(),
            ));
        };
        let Some(li) = attention.layers.iter().position(|l| *l == task.layer) else {
            let list: Vec<String> = attention.layers.iter().map(u32::to_string).collect();
            return Err(BackendError::InvalidInput {
                field: "layer".into(),
                reason: format!(
                    "layer {} is not exported: the model exports attention for layers {} \
                     (ata.attention_layers) of {}",
                    task.layer,
                    list.join(","),
                    self.contract.num_layers
                ),
            });
        };
        let specs = task
            .cameras
            .iter()
            .map(|name| {
                self.contract.cameras.iter().find(|c| &c.name == name).ok_or_else(|| {
                    BackendError::InvalidInput {
                        field: "cameras".into(),
                        reason: format!("unknown camera {name:?}"),
                    }
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let feeds = self.contract.encode(obs)?;
        let (shape, values) = run(&mut self.session, feeds, options, ATTENTION_OUTPUT)?;
        let (heads, seq) = self.attention_shape(&shape)?;
        if values.len() != attention.layers.len() * heads * seq {
            return Err(internal(
                ATTENTION_OUTPUT,
                format!("{} values for shape {shape:?}", values.len()),
            ));
        }
        let layer = &values[li * heads * seq..(li + 1) * heads * seq];
        Ok(specs
            .into_iter()
            .map(|c| {
                let (start, n) = (c.token_offset as usize, (c.grid_rows * c.grid_cols) as usize);
                let head = |h: usize| &layer[h * seq + start..h * seq + start + n];
                let values = if task.per_head {
                    (0..heads).flat_map(|h| head(h).iter().copied()).collect()
                } else {
                    let mut mean = vec![0f32; n];
                    for h in 0..heads {
                        for (m, v) in mean.iter_mut().zip(head(h)) {
                            *m += v;
                        }
                    }
                    mean.iter_mut().for_each(|m| *m /= heads as f32);
                    mean
                };
                CameraAttention {
                    camera: c.name.clone(),
                    heads: if task.per_head { heads as u32 } else { 1 },
                    grid_rows: c.grid_rows,
                    grid_cols: c.grid_cols,
                    values,
                }
            })
            .collect())
    }
}

/// Runs `session` on `feeds` and returns the one selected output, copied.
fn run(
    session: &mut Session,
    feeds: Vec<Feed>,
    options: &RunOptions<HasSelectedOutputs>,
    output: &str,
) -> Result<(Vec<i64>, Vec<f32>), BackendError> {
    let mut inputs: Vec<(Cow<'static, str>, SessionInputValue<'static>)> =
        Vec::with_capacity(feeds.len());
    for f in feeds {
        let value: SessionInputValue<'static> = match f.data {
            FeedData::F32(v) => Tensor::from_array((f.shape, v)).map(Into::into),
            FeedData::I64(v) => Tensor::from_array((f.shape, v)).map(Into::into),
            FeedData::I32(v) => Tensor::from_array((f.shape, v)).map(Into::into),
        }
        .map_err(|e| internal(&format!("input {}", f.name), e))?;
        inputs.push((Cow::Owned(f.name), value));
    }
    let outputs = session.run_with_options(inputs, options).map_err(|e| internal("run", e))?;
    let value =
        outputs.get(output).ok_or_else(|| internal(output, "the run returned no such output"))?;
    let (shape, data) = value.try_extract_tensor::<f32>().map_err(|e| internal(output, e))?;
    Ok((shape.to_vec(), data.to_vec()))
}
