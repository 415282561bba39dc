//! The MAPPO networks as burn modules, and their flat weight layout.
//!
//! * [`Actor`] (π_θ): obs → h → h (ReLU) with two heads, task-choice logits `[choices]` and the
//!   drive mean `[drive]`, plus a state-independent `log_std [drive]`. One actor is shared by every
//!   robot; role and agent id are part of the observation.
//! * [`Critic`] (V_φ): centralized state → h → h (ReLU) → 1.
//! * [`Policy`]: both, in the order of [`ModelDims::tensors`] (`actor.*` then `critic.*`).
//!
//! Initialisation follows the MAPPO reference: orthogonal weights with gain √2 on hidden layers,
//! 0.01 on the task and drive heads, 1 on the value head; zero biases; `log_std` = 0. The orthogonal
//! matrices come from a seeded Gram–Schmidt in plain Rust (burn's `Initializer::Orthogonal` draws from
//! the backend's global RNG and initialises the bias with the same rule), so a seed fixes the weights.
//!
//! [`Policy::to_flat`] / [`Policy::load_flat`] convert to and from the `Vec<f32>` of a weights
//! message: each tensor row-major, Linear weights `[d_in, d_out]`, in [`TENSOR_NAMES`] order. Both
//! walk the module with burn's `ModuleVisitor` / `ModuleMapper`: `load_flat` finds each parameter's
//! slice by its dotted path and checks its size; `to_flat` relies on the visit order (field order),
//! which a debug assertion and `tests::flat_round_trip_is_exact_and_in_layout_order` pin to the
//! layout.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::nn::Linear;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor, TensorData};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;
use sitecrew_ipc_schema::{ModelDims, TENSOR_NAMES};

use crate::LearnerError;

/// Logit given to a task choice the action mask forbids.
pub const MASKED_LOGIT: f32 = -1e9;

/// Orthogonal-init gains of the MAPPO reference.
pub const GAIN_HIDDEN: f64 = std::f64::consts::SQRT_2;
/// Gain of the task and drive heads.
pub const GAIN_POLICY_HEAD: f64 = 0.01;
/// Gain of the value head.
pub const GAIN_VALUE_HEAD: f64 = 1.0;

/// The shared actor π_θ.
#[derive(Module, Debug)]
pub struct Actor {
    /// obs → hidden.
    pub l1: Linear,
    /// hidden → hidden.
    pub l2: Linear,
    /// hidden → task-choice logits.
    pub task: Linear,
    /// hidden → drive mean.
    pub drive: Linear,
    /// State-independent log standard deviation of the drive Gaussian.
    pub log_std: Param<Tensor<1>>,
}

/// The centralized critic V_φ.
#[derive(Module, Debug)]
pub struct Critic {
    /// state → hidden.
    pub l1: Linear,
    /// hidden → hidden.
    pub l2: Linear,
    /// hidden → value.
    pub value: Linear,
}

/// Actor and critic together; its parameters, visited in field order, are the weights message.
#[derive(Module, Debug)]
pub struct Policy {
    /// π_θ.
    pub actor: Actor,
    /// V_φ.
    pub critic: Critic,
}

/// What [`Policy::forward`] returns, row-major on plain vectors.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyOutput {
    /// Masked task logits `[n × choices]` (forbidden choices hold [`MASKED_LOGIT`]).
    pub logits: Vec<f32>,
    /// Drive means `[n × drive]`.
    pub drive_mean: Vec<f32>,
    /// `log_std [drive]` (state-independent).
    pub log_std: Vec<f32>,
    /// Critic values `[n]` (in the normalized space when value normalization is on).
    pub value: Vec<f32>,
}

/// A semi-orthogonal `[rows, cols]` matrix (row-major) times `gain`, from a seeded Gaussian draw
/// made orthonormal by (twice-applied) modified Gram–Schmidt — what `torch.nn.init.orthogonal_`
/// computes with a QR.
pub fn orthogonal(rows: usize, cols: usize, gain: f64, rng: &mut Pcg64Mcg) -> Vec<f32> {
    let (long, short) = if rows >= cols { (rows, cols) } else { (cols, rows) };
    // `short` vectors of length `long`, made orthonormal.
    let mut v: Vec<Vec<f64>> = (0..short).map(|_| (0..long).map(|_| normal(rng)).collect()).collect();
    for i in 0..short {
        for _pass in 0..2 {
            for j in 0..i {
                let dot: f64 = v[i].iter().zip(&v[j]).map(|(a, b)| a * b).sum();
                let (head, tail) = v.split_at_mut(i);
                for (x, y) in tail[0].iter_mut().zip(&head[j]) {
                    *x -= dot * y;
                }
            }
        }
        let norm = v[i].iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
        v[i].iter_mut().for_each(|x| *x /= norm);
    }
    let mut out = vec![0.0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            let x = if rows >= cols { v[c][r] } else { v[r][c] };
            out[r * cols + c] = (gain * x) as f32;
        }
    }
    out
}

/// One standard normal draw (Box–Muller).
fn normal(rng: &mut Pcg64Mcg) -> f64 {
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// A Linear layer `[d_in, d_out]` with an orthogonal weight and a zero bias.
fn linear(d_in: usize, d_out: usize, gain: f64, rng: &mut Pcg64Mcg, device: &Device) -> Linear {
    let w = orthogonal(d_in, d_out, gain, rng);
    Linear {
        weight: Param::from_data(TensorData::new(w, [d_in, d_out]), device),
        bias: Some(Param::from_data(TensorData::new(vec![0.0f32; d_out], [d_out]), device)),
    }
}

impl Actor {
    /// A freshly initialised actor.
    pub fn new(dims: &ModelDims, rng: &mut Pcg64Mcg, device: &Device) -> Self {
        let (o, h, c, d) = (dims.obs as usize, dims.hidden as usize, dims.choices as usize, dims.drive as usize);
        Self {
            l1: linear(o, h, GAIN_HIDDEN, rng, device),
            l2: linear(h, h, GAIN_HIDDEN, rng, device),
            task: linear(h, c, GAIN_POLICY_HEAD, rng, device),
            drive: linear(h, d, GAIN_POLICY_HEAD, rng, device),
            log_std: Param::from_data(TensorData::new(vec![0.0f32; d], [d]), device),
        }
    }

    /// `(logits [n, choices], drive_mean [n, drive])`; `mask_add` is 0 for allowed choices and
    /// [`MASKED_LOGIT`] for forbidden ones (see [`mask_to_additive`]).
    pub fn forward(&self, obs: Tensor<2>, mask_add: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let (logits, mean) = self.heads(obs);
        (logits + mask_add, mean)
    }

    /// `(raw logits [n, choices], drive_mean [n, drive])`, before masking (training masks on the host).
    pub fn heads(&self, obs: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let x = self.trunk(obs);
        (self.task.forward(x.clone()), self.drive.forward(x))
    }

    /// Both heads as one `[n, choices + drive]` output — per row the raw logits, then the drive
    /// mean — for training. `obs_1 [n, obs + 1]` is the observation with a trailing column of
    /// ones, which folds the first layer's bias into its product ([`linear_ones`]); the two heads
    /// run as one product with their weights side by side (`[h, choices + drive]`). Against
    /// [`Actor::heads`] this saves two products, three bias adds and their backward per step.
    pub fn heads_fused(&self, obs_1: Tensor<2>) -> Tensor<2> {
        let x = relu(linear_ones(&self.l1, obs_1));
        let x = relu(self.l2.forward(x));
        let weight = Tensor::cat(vec![self.task.weight.val(), self.drive.weight.val()], 1);
        let bias = Tensor::cat(vec![bias_or_zeros(&self.task), bias_or_zeros(&self.drive)], 0);
        x.matmul(weight) + bias.unsqueeze::<2>()
    }

    /// The shared trunk: obs → h → h with ReLU.
    fn trunk(&self, obs: Tensor<2>) -> Tensor<2> {
        let x = relu(self.l1.forward(obs));
        relu(self.l2.forward(x))
    }
}

impl Critic {
    /// A freshly initialised critic.
    pub fn new(dims: &ModelDims, rng: &mut Pcg64Mcg, device: &Device) -> Self {
        let (s, h) = (dims.state as usize, dims.hidden as usize);
        Self {
            l1: linear(s, h, GAIN_HIDDEN, rng, device),
            l2: linear(h, h, GAIN_HIDDEN, rng, device),
            value: linear(h, 1, GAIN_VALUE_HEAD, rng, device),
        }
    }

    /// Values `[n, 1]`.
    pub fn forward(&self, state: Tensor<2>) -> Tensor<2> {
        let x = relu(self.l1.forward(state));
        let x = relu(self.l2.forward(x));
        self.value.forward(x)
    }

    /// [`Critic::forward`] for training: `state_1 [n, state + 1]` has a trailing column of ones,
    /// which folds the first layer's bias into its product ([`linear_ones`]).
    pub fn forward_ones(&self, state_1: Tensor<2>) -> Tensor<2> {
        let x = relu(linear_ones(&self.l1, state_1));
        let x = relu(self.l2.forward(x));
        self.value.forward(x)
    }
}

/// The bias of `l` (zeros where it has none), `[d_out]`.
fn bias_or_zeros(l: &Linear) -> Tensor<1> {
    match &l.bias {
        Some(b) => b.val(),
        None => Tensor::zeros([l.weight.dims()[1]], &l.weight.device()),
    }
}

/// `x_1 [n, d_in + 1]` — inputs with a trailing column of ones — times `[weight; bias]`
/// (`[d_in + 1, d_out]`): the Linear with its bias folded into the product, so that neither a
/// broadcast add nor its backward (a column sum over the rows) runs; the bias gradient comes out
/// of the weight-gradient product as its last row.
pub fn linear_ones(l: &Linear, x_1: Tensor<2>) -> Tensor<2> {
    let w = Tensor::cat(vec![l.weight.val(), bias_or_zeros(l).unsqueeze::<2>()], 0);
    x_1.matmul(w)
}

/// `0` for allowed choices (`mask != 0`) and [`MASKED_LOGIT`] for forbidden ones.
pub fn mask_to_additive(mask: &[u8]) -> Vec<f32> {
    mask.iter().map(|&m| if m != 0 { 0.0 } else { MASKED_LOGIT }).collect()
}

impl Policy {
    /// Fresh actor and critic, weights fixed by `seed`.
    pub fn new(dims: &ModelDims, seed: u64, device: &Device) -> Self {
        let mut rng = Pcg64Mcg::seed_from_u64(seed);
        let actor = Actor::new(dims, &mut rng, device);
        let critic = Critic::new(dims, &mut rng, device);
        Self { actor, critic }
    }

    /// The dims, read back from the parameter shapes.
    pub fn dims(&self) -> ModelDims {
        let [obs, hidden] = self.actor.l1.weight.shape().dims::<2>();
        let [_, choices] = self.actor.task.weight.shape().dims::<2>();
        let [_, drive] = self.actor.drive.weight.shape().dims::<2>();
        let [state, _] = self.critic.l1.weight.shape().dims::<2>();
        ModelDims {
            obs: obs as u32,
            state: state as u32,
            hidden: hidden as u32,
            choices: choices as u32,
            drive: drive as u32,
        }
    }

    /// The weights message: every tensor of [`ModelDims::tensors`], in order.
    pub fn to_flat(&self) -> Vec<f32> {
        let dims = self.dims();
        let mut visitor = FlatWriter { path: Vec::new(), out: Vec::with_capacity(dims.total_len()), names: Vec::new() };
        self.visit(&mut visitor);
        debug_assert_eq!(visitor.names, TENSOR_NAMES);
        visitor.out
    }

    /// Replace every parameter by the matching slice of a weights message (parameter ids, and so
    /// optimizer state, are kept). Refuses a message of the wrong length.
    pub fn load_flat(self, weights: &[f32]) -> Result<Self, LearnerError> {
        let dims = self.dims();
        let expected = dims.total_len();
        if weights.len() != expected {
            return Err(LearnerError::WeightsLength { expected, got: weights.len() });
        }
        let mut mapper = FlatReader { dims, weights, path: Vec::new(), error: None, seen: 0 };
        let out = self.map(&mut mapper);
        if let Some(e) = mapper.error {
            return Err(e);
        }
        if mapper.seen != TENSOR_NAMES.len() {
            return Err(LearnerError::Layout(format!(
                "the module has {} parameters, the layout {}",
                mapper.seen,
                TENSOR_NAMES.len()
            )));
        }
        Ok(out)
    }

    /// Forward on plain rows without autodiff (`valid()`): `obs [n × obs]`, `state [n × state]`,
    /// `mask [n × choices]` (1 = allowed). Returns masked logits, drive means, `log_std` and values.
    pub fn forward(&self, obs: &[f32], state: &[f32], mask: &[u8]) -> Result<PolicyOutput, LearnerError> {
        let dims = self.dims();
        let (o, s, c) = (dims.obs as usize, dims.state as usize, dims.choices as usize);
        let n = obs.len() / o.max(1);
        for (field, got, expected) in
            [("obs", obs.len(), n * o), ("state", state.len(), n * s), ("mask", mask.len(), n * c)]
        {
            if got != expected {
                return Err(LearnerError::Shape { field, expected, got });
            }
        }
        let model = self.valid();
        let device = model.actor.l1.weight.device();
        let obs = Tensor::<2>::from_data(TensorData::new(obs.to_vec(), [n, o]), &device);
        let state = Tensor::<2>::from_data(TensorData::new(state.to_vec(), [n, s]), &device);
        let mask = Tensor::<2>::from_data(TensorData::new(mask_to_additive(mask), [n, c]), &device);
        let (logits, mean) = model.actor.forward(obs, mask);
        let value = model.critic.forward(state);
        Ok(PolicyOutput {
            logits: to_vec(logits)?,
            drive_mean: to_vec(mean)?,
            log_std: to_vec(model.actor.log_std.val())?,
            value: to_vec(value)?,
        })
    }
}

/// A tensor's elements as `Vec<f32>`.
pub(crate) fn to_vec<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>, LearnerError> {
    t.into_data().try_into_vec::<f32>().map_err(|e| LearnerError::Backend(format!("{e:?}")))
}

/// Appends every float parameter, checking the visit order against [`TENSOR_NAMES`].
struct FlatWriter {
    path: Vec<String>,
    out: Vec<f32>,
    names: Vec<String>,
}

impl ModuleVisitor for FlatWriter {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.names.push(self.path.join("."));
        let data = param.val().into_data();
        match data.as_slice::<f32>() {
            Ok(s) => self.out.extend_from_slice(s),
            // Parameters are created as f32; any other dtype is converted.
            Err(_) => self.out.extend(data.iter::<f32>()),
        }
    }
}

/// Rebuilds every float parameter from its slice of a weights message, found by dotted path.
struct FlatReader<'a> {
    dims: ModelDims,
    weights: &'a [f32],
    path: Vec<String>,
    error: Option<LearnerError>,
    seen: usize,
}

impl ModuleMapper for FlatReader<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        self.seen += 1;
        let name = self.path.join(".");
        let Some(spec) = self.dims.tensors().into_iter().find(|t| t.name == name) else {
            self.error.get_or_insert(LearnerError::Layout(format!("parameter `{name}` is not in the layout")));
            return param;
        };
        let shape = param.shape();
        if shape.num_elements() != spec.len() {
            self.error.get_or_insert(LearnerError::Layout(format!(
                "parameter `{name}` has {} elements, the layout {}",
                shape.num_elements(),
                spec.len()
            )));
            return param;
        }
        let values = self.weights[spec.range()].to_vec();
        param.map(|t| {
            let device = t.device();
            let grad = t.is_require_grad();
            let fresh = Tensor::<D>::from_data(TensorData::new(values, shape), &device);
            if grad { fresh.require_grad() } else { fresh }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dims() -> ModelDims {
        ModelDims { obs: 5, state: 7, hidden: 6, choices: 3, drive: 2 }
    }

    #[test]
    fn orthogonal_is_orthonormal_times_gain() {
        let mut rng = Pcg64Mcg::seed_from_u64(1);
        for (rows, cols) in [(8, 3), (3, 8), (5, 5)] {
            let w = orthogonal(rows, cols, 2.0, &mut rng);
            // The shorter side's vectors have norm 2 and are pairwise orthogonal.
            let (short, long) = (rows.min(cols), rows.max(cols));
            let at = |i: usize, k: usize| if rows >= cols { w[k * cols + i] } else { w[i * cols + k] };
            for i in 0..short {
                for j in 0..short {
                    let dot: f32 = (0..long).map(|k| at(i, k) * at(j, k)).sum();
                    let want = if i == j { 4.0 } else { 0.0 };
                    assert!((dot - want).abs() < 1e-4, "{rows}x{cols} ({i},{j}): {dot}");
                }
            }
        }
    }

    #[test]
    fn init_has_zero_biases_zero_log_std_and_small_heads() {
        let d = dims();
        let p = Policy::new(&d, 3, &Device::flex());
        let flat = p.to_flat();
        assert_eq!(flat.len(), d.total_len());
        let t = d.tensors();
        for k in [1, 3, 5, 7, 8, 10, 12, 14] {
            assert!(flat[t[k].range()].iter().all(|&x| x == 0.0), "{} not zero", t[k].name);
        }
        // task head: gain 0.01, so every entry is within 0.01 in magnitude.
        assert!(flat[t[4].range()].iter().all(|x| x.abs() <= 0.01 + 1e-7));
        assert!(flat[t[4].range()].iter().any(|&x| x != 0.0));
    }

    #[test]
    fn flat_round_trip_is_exact_and_in_layout_order() {
        let d = dims();
        let device = Device::flex().autodiff();
        let p = Policy::new(&d, 7, &device);
        // A message whose every element encodes its own index: loading then writing gives it back
        // bit for bit, which also proves the visit order equals the layout order.
        let msg: Vec<f32> = (0..d.total_len()).map(|i| i as f32 * 0.5 - 3.0).collect();
        let q = p.load_flat(&msg).unwrap();
        assert_eq!(q.to_flat(), msg);
        assert_eq!(
            q.actor.log_std.val().into_data().try_into_vec::<f32>().unwrap(),
            msg[d.tensor(sitecrew_ipc_schema::Tensor::LogStd).range()].to_vec()
        );
        // The critic value bias is the last element.
        let vb = q.critic.value.bias.as_ref().unwrap().val().into_data().try_into_vec::<f32>().unwrap();
        assert_eq!(vb, vec![*msg.last().unwrap()]);
        // A weight [d_in, d_out] row-major: element (1, 0) of actor.l1.weight is at offset d_out.
        let w = q.actor.l1.weight.val().into_data().try_into_vec::<f32>().unwrap();
        assert_eq!(w[d.hidden as usize], msg[d.hidden as usize]);
        // Parameters still train after a load.
        assert!(q.actor.l1.weight.val().is_require_grad());
    }

    #[test]
    fn training_forwards_match_the_plain_ones() {
        let d = ModelDims { obs: 5, state: 7, hidden: 16, choices: 3, drive: 2 };
        let device = Device::flex().autodiff();
        // Non-zero biases, so that folding them into the products is tested.
        let msg: Vec<f32> = (0..d.total_len()).map(|i| ((i * 37 % 101) as f32 / 101.0 - 0.5) * 0.8).collect();
        let p = Policy::new(&d, 1, &device).load_flat(&msg).unwrap();
        let n = 9;
        let rows = |w: usize, ones: bool| -> Vec<f32> {
            let mut v = Vec::new();
            for r in 0..n {
                v.extend((0..w).map(|k| ((r * w + k) as f32 * 0.37).sin()));
                if ones {
                    v.push(1.0);
                }
            }
            v
        };
        let t = |v: Vec<f32>, w: usize| Tensor::<2>::from_data(TensorData::new(v, [n, w]), &device);
        let (o, s) = (d.obs as usize, d.state as usize);
        let (logits, mean) = p.actor.heads(t(rows(o, false), o));
        let fused = to_vec(p.actor.heads_fused(t(rows(o, true), o + 1))).unwrap();
        let (logits, mean) = (to_vec(logits).unwrap(), to_vec(mean).unwrap());
        for r in 0..n {
            let want = [&logits[r * 3..r * 3 + 3], &mean[r * 2..r * 2 + 2]].concat();
            for (a, b) in fused[r * 5..r * 5 + 5].iter().zip(&want) {
                assert!((a - b).abs() < 1e-5, "row {r}: {a} vs {b}");
            }
        }
        let v = to_vec(p.critic.forward(t(rows(s, false), s))).unwrap();
        let v1 = to_vec(p.critic.forward_ones(t(rows(s, true), s + 1))).unwrap();
        for (a, b) in v.iter().zip(&v1) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
    }

    #[test]
    fn load_flat_refuses_wrong_length() {
        let d = dims();
        let p = Policy::new(&d, 7, &Device::flex());
        let err = p.load_flat(&vec![0.0; d.total_len() - 1]).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains(&format!("expected {}", d.total_len())) && msg.contains(&format!("got {}", d.total_len() - 1)),
            "{msg}"
        );
    }

    #[test]
    fn forward_masks_and_matches_a_hand_computation() {
        use sitecrew_ipc_schema::Tensor as W;
        // obs → relu(l1) → relu(l2) → heads, with weights set by hand through a flat message.
        let d = ModelDims { obs: 2, state: 1, hidden: 2, choices: 3, drive: 1 };
        let mut msg = vec![0.0f32; d.total_len()];
        let mut set = |k: W, v: &[f32]| msg[d.tensor(k).range()].copy_from_slice(v);
        set(W::ActorL1Weight, &[1.0, 0.0, 0.0, 1.0]); // identity
        set(W::ActorL1Bias, &[0.0, -1.0]); // h1 = relu(x0), h2 = relu(x1 - 1)
        set(W::ActorL2Weight, &[1.0, 0.0, 0.0, 1.0]); // identity
        set(W::ActorTaskWeight, &[1.0, 2.0, 3.0, 0.0, 0.0, 1.0]); // task: [h1, 2 h1, 3 h1 + h2]
        set(W::ActorDriveWeight, &[0.5, 0.5]); // drive mean = 0.5 (h1 + h2)
        set(W::LogStd, &[-0.5]);
        set(W::CriticL1Weight, &[2.0, 2.0]); // [2 s, 2 s]
        set(W::CriticL2Weight, &[1.0, 0.0, 0.0, 1.0]);
        set(W::CriticValueWeight, &[1.0, 1.0]);
        set(W::CriticValueBias, &[0.25]);
        let p = Policy::new(&d, 0, &Device::flex()).load_flat(&msg).unwrap();
        let out = p.forward(&[2.0, 3.0], &[1.5], &[1, 0, 1]).unwrap();
        // h = [2, 2]: logits [2, 4, 8] with choice 1 masked.
        assert_eq!(out.logits, vec![2.0, MASKED_LOGIT + 4.0, 8.0]);
        assert_eq!(out.drive_mean, vec![2.0]);
        assert_eq!(out.log_std, vec![-0.5]);
        assert_eq!(out.value, vec![3.0 + 3.0 + 0.25]);
        assert!(p.forward(&[2.0, 3.0], &[1.5, 2.0], &[1, 0, 1]).is_err());
    }
}
