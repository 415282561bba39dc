//! The actor's batched inference kernel: the policy MLP (task logits and drive mean) and action
//! sampling, read straight from a flat weights message. (The critic is the learner's alone.)
//!
//! The weights are the `[f32]` of a weights message in [`ModelDims::tensors`] order (the actor
//! reads them in place from the received shared-memory sample). Every linear layer is `[d_in,
//! d_out]` row-major, so `y[r, :] = b + Σ_k x[r, k] · W[k, :]` is an axpy over `d_out` contiguous
//! floats; the kernel computes it as register tiles of `MR` rows × `NR` columns (the accumulators
//! stay in SIMD registers while `k` runs over `d_in`), which the compiler vectorizes from plain
//! loops. The two hidden layers are read in place; only the small output heads are repacked per
//! call (task and drive heads side by side, zero-padded to a multiple of 8 columns: `hidden · 8`
//! floats, ≈0.7 µs per call with the validation, under 1 ns per row of a 768-row batch), which
//! lets them use the same tiles.
//!
//! On x86-64 the tiles are compiled three times — the portable baseline (SSE2, separate multiply
//! and add), AVX2 + FMA, and AVX-512 — and [`Scratch::new`] picks the widest the CPU has at run
//! time ([`Isa`]). The fused paths round differently from the portable one (≈1e-7 relative per
//! multiply–add); the portable path computes exactly the sums of [`reference`](mod@reference) in
//! the same order, so it is bit-identical to it. The only `unsafe` is calling those `#[target_feature]` functions,
//! sound because a [`Scratch`] only ever holds an [`Isa`] the CPU was detected to have. Rows go
//! through all three layers in chunks of 96, so the activations stay in L1 next to the weights.
//!
//! Sampling ([`sample`]) draws a masked categorical task choice and a diagonal Gaussian drive
//! (written unclipped; the simulator clips it), and returns `log π(choice)` and `Σ log p(drive)`
//! apart, `log p` the clipped-action likelihood of [`sitecrew_ipc_schema::drive`]: the drive is
//! part of the action only where the simulator let it move the robot, which is known after the
//! step. [`log_prob`] evaluates the sum for given actions (the drive only where `steered` says)
//! and [`deterministic`] acts without sampling (argmax, expected executed drive).

use rand::{Rng, RngExt};
use rand_distr::StandardNormal;
use sitecrew_ipc_schema::{ModelDims, Tensor as W, drive};

/// Rows per pass through the three layers: a chunk's activations (`CHUNK · hidden` floats per
/// layer) stay in L1 next to the weights. A multiple of every tile height.
const CHUNK: usize = 96;

/// A buffer of the wrong size, or an action outside the model.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KernelError {
    /// A slice does not have the length the dims and the row count call for.
    #[error("buffer `{buffer}` has {got} elements, expected {expected}")]
    Length {
        /// Name of the argument.
        buffer: &'static str,
        /// Length the dims and `n` call for.
        expected: usize,
        /// Length passed.
        got: usize,
    },
    /// Sampling needs at least one task choice (the last one is "wait").
    #[error("the model has no task choices (choices = 0)")]
    NoChoices,
    /// A given task choice is not below `choices`.
    #[error("row {row}: choice {choice} is out of range (choices = {choices})")]
    Choice {
        /// Row of the batch.
        row: usize,
        /// The choice given.
        choice: u32,
        /// Number of choices of the model.
        choices: usize,
    },
}

fn check(buffer: &'static str, expected: usize, got: usize) -> Result<(), KernelError> {
    if expected == got { Ok(()) } else { Err(KernelError::Length { buffer, expected, got }) }
}

/// A weights message (the policy only) or a whole learner flat (policy, then critic).
fn check_weights(dims: &ModelDims, weights: &[f32]) -> Result<(), KernelError> {
    if weights.len() == dims.total_len() { Ok(()) } else { check("weights", dims.actor_len(), weights.len()) }
}

/// Which compiled version of the matmul tiles runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Isa {
    /// The target's baseline (SSE2 on x86-64), multiply then add, 3 × 16 tiles: bit-identical to
    /// [`reference`](mod@reference).
    Portable,
    /// x86-64 AVX2 with fused multiply–add, 6 × 16 tiles (12 of the 16 ymm registers).
    Avx2Fma,
    /// x86-64 AVX-512F with fused multiply–add, 12 × 32 tiles (24 of the 32 zmm registers).
    Avx512,
}

impl Isa {
    /// Whether this CPU can run it.
    pub fn available(self) -> bool {
        match self {
            Isa::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Fma => std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma"),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("fma"),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The widest available on this CPU.
    pub fn detect() -> Isa {
        [Isa::Avx512, Isa::Avx2Fma].into_iter().find(|isa| isa.available()).unwrap_or(Isa::Portable)
    }

    /// Every version this CPU can run, portable first.
    pub fn all_available() -> Vec<Isa> {
        [Isa::Portable, Isa::Avx2Fma, Isa::Avx512].into_iter().filter(|isa| isa.available()).collect()
    }
}

/// Reusable work buffers (hidden activations, the packed heads) and the chosen [`Isa`]. They grow
/// to the largest batch seen; after the first call of a given size no call allocates.
#[derive(Debug, Clone)]
pub struct Scratch {
    /// Invariant: `isa.available()` (the SIMD paths rely on it).
    isa: Isa,
    h1: Vec<f32>,
    h2: Vec<f32>,
    head_w: Vec<f32>,
    head_b: Vec<f32>,
    head_y: Vec<f32>,
}

impl Default for Scratch {
    fn default() -> Self {
        Self::new()
    }
}

impl Scratch {
    /// Empty buffers and the widest [`Isa`] of this CPU.
    pub fn new() -> Self {
        Self::with_isa(Isa::detect())
    }

    /// Empty buffers and the given [`Isa`], or [`Isa::Portable`] where this CPU lacks it.
    pub fn with_isa(isa: Isa) -> Self {
        let isa = if isa.available() { isa } else { Isa::Portable };
        Self { isa, h1: Vec::new(), h2: Vec::new(), head_w: Vec::new(), head_b: Vec::new(), head_y: Vec::new() }
    }

    /// The version that runs.
    pub fn isa(&self) -> Isa {
        self.isa
    }
}

/// The first `len` floats of `v`, grown (with zeros) if it is shorter.
fn grow(v: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if v.len() < len {
        v.resize(len, 0.0);
    }
    &mut v[..len]
}

/// Packs the head weights `[d_in, widths[i]]` (and biases) side by side into `[d_in, padded]`,
/// zero-padded, with `padded` the total width rounded up to a multiple of 8. Returns `padded`.
fn pack_heads<'a>(
    heads: &[(&[f32], &[f32], usize)],
    d_in: usize,
    w_buf: &'a mut Vec<f32>,
    b_buf: &'a mut Vec<f32>,
) -> (usize, &'a [f32], &'a [f32]) {
    let total: usize = heads.iter().map(|h| h.2).sum();
    let padded = total.div_ceil(8) * 8;
    let pw = grow(w_buf, d_in * padded);
    let pb = grow(b_buf, padded);
    pw.fill(0.0);
    pb.fill(0.0);
    let mut col = 0;
    for &(w, b, width) in heads {
        for k in 0..d_in {
            pw[k * padded + col..][..width].copy_from_slice(&w[k * width..][..width]);
        }
        pb[col..col + width].copy_from_slice(b);
        col += width;
    }
    (padded, pw, pb)
}

/// Batched actor forward over `n` rows: `obs` is `[n, dims.obs]`, `weights` a weights message
/// (the policy's `dims.actor_len()` floats) or a checkpoint's whole flat (`dims.total_len()`; the
/// critic's tensors after the actor's are not read). Writes the task logits
/// `[n, dims.choices]` and the drive means `[n, dims.drive]`.
pub fn forward(
    dims: &ModelDims,
    weights: &[f32],
    obs: &[f32],
    n: usize,
    scratch: &mut Scratch,
    out_logits: &mut [f32],
    out_mean: &mut [f32],
) -> Result<(), KernelError> {
    let (o, h, c, d) = (dims.obs as usize, dims.hidden as usize, dims.choices as usize, dims.drive as usize);
    check_weights(dims, weights)?;
    check("obs", n * o, obs.len())?;
    check("out_logits", n * c, out_logits.len())?;
    check("out_mean", n * d, out_mean.len())?;
    let w = |k: W| &weights[dims.tensor(k).range()];
    let Scratch { isa, h1, h2, head_w, head_b, head_y } = scratch;
    let (padded, pw, pb) = pack_heads(
        &[(w(W::ActorTaskWeight), w(W::ActorTaskBias), c), (w(W::ActorDriveWeight), w(W::ActorDriveBias), d)],
        h,
        head_w,
        head_b,
    );
    let rows = n.min(CHUNK);
    let (h1, h2, y) = (grow(h1, rows * h), grow(h2, rows * h), grow(head_y, rows * padded));
    for r0 in (0..n).step_by(CHUNK) {
        let m = CHUNK.min(n - r0);
        let (h1, h2, y) = (&mut h1[..m * h], &mut h2[..m * h], &mut y[..m * padded]);
        dense(*isa, &obs[r0 * o..(r0 + m) * o], m, o, w(W::ActorL1Weight), w(W::ActorL1Bias), h, h1, true);
        dense(*isa, h1, m, h, w(W::ActorL2Weight), w(W::ActorL2Bias), h, h2, true);
        dense(*isa, h2, m, h, pw, pb, padded, y, false);
        for (i, row) in y.chunks_exact(padded).enumerate() {
            out_logits[(r0 + i) * c..][..c].copy_from_slice(&row[..c]);
            out_mean[(r0 + i) * d..][..d].copy_from_slice(&row[c..c + d]);
        }
    }
    Ok(())
}

/// `acc + a · b`, fused or not.
trait Madd {
    fn madd(a: f32, b: f32, acc: f32) -> f32;
}

/// Multiply, round, add, round (what `acc += a * b` does).
struct Unfused;

impl Madd for Unfused {
    #[inline(always)]
    fn madd(a: f32, b: f32, acc: f32) -> f32 {
        acc + a * b
    }
}

/// One rounding (`vfmadd`); only used where the CPU has FMA, else `mul_add` is a libm call.
#[cfg(target_arch = "x86_64")]
struct Fused;

#[cfg(target_arch = "x86_64")]
impl Madd for Fused {
    #[inline(always)]
    fn madd(a: f32, b: f32, acc: f32) -> f32 {
        a.mul_add(b, acc)
    }
}

/// `y = x · W + b` (then ReLU if `relu`) for `x: [n, d_in]`, `W: [d_in, d_out]`, `y: [n, d_out]`.
#[allow(clippy::too_many_arguments)]
fn dense(isa: Isa, x: &[f32], n: usize, d_in: usize, w: &[f32], b: &[f32], d_out: usize, y: &mut [f32], relu: bool) {
    assert!(x.len() == n * d_in && w.len() == d_in * d_out && b.len() == d_out && y.len() == n * d_out);
    match isa {
        // SAFETY: a `Scratch` only holds an `Isa` whose `available()` was true (`Scratch::with_isa`),
        // so the CPU has every feature these functions are compiled for.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::dense_avx512(x, n, d_in, w, b, d_out, y, relu) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Avx2Fma => unsafe { x86::dense_avx2(x, n, d_in, w, b, d_out, y, relu) },
        _ => dense_body::<Unfused, 3, 16>(x, n, d_in, w, b, d_out, y, relu),
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Fused, dense_body};

    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn dense_avx2(
        x: &[f32],
        n: usize,
        d_in: usize,
        w: &[f32],
        b: &[f32],
        d_out: usize,
        y: &mut [f32],
        relu: bool,
    ) {
        dense_body::<Fused, 6, 16>(x, n, d_in, w, b, d_out, y, relu)
    }

    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) fn dense_avx512(
        x: &[f32],
        n: usize,
        d_in: usize,
        w: &[f32],
        b: &[f32],
        d_out: usize,
        y: &mut [f32],
        relu: bool,
    ) {
        dense_body::<Fused, 12, 32>(x, n, d_in, w, b, d_out, y, relu)
    }
}

/// Column blocks of `NR`, then of 8, then the last `d_out % 8` columns one row at a time.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn dense_body<M: Madd, const MR: usize, const NR: usize>(
    x: &[f32],
    n: usize,
    d_in: usize,
    w: &[f32],
    b: &[f32],
    d_out: usize,
    y: &mut [f32],
    relu: bool,
) {
    let mut j0 = 0;
    while j0 + NR <= d_out {
        col_block::<M, MR, NR>(x, n, d_in, w, b, d_out, j0, y, relu);
        j0 += NR;
    }
    while j0 + 8 <= d_out {
        col_block::<M, MR, 8>(x, n, d_in, w, b, d_out, j0, y, relu);
        j0 += 8;
    }
    if j0 < d_out {
        for r in 0..n {
            let xr = &x[r * d_in..][..d_in];
            let yr = &mut y[r * d_out + j0..(r + 1) * d_out];
            yr.copy_from_slice(&b[j0..]);
            for (k, &xv) in xr.iter().enumerate() {
                for (acc, &wv) in yr.iter_mut().zip(&w[k * d_out + j0..(k + 1) * d_out]) {
                    *acc = M::madd(xv, wv, *acc);
                }
            }
            if relu {
                yr.iter_mut().for_each(|v| *v = v.max(0.0));
            }
        }
    }
}

/// Columns `j0..j0 + NR` of every row: tiles of `MR` rows, then single rows.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn col_block<M: Madd, const MR: usize, const NR: usize>(
    x: &[f32],
    n: usize,
    d_in: usize,
    w: &[f32],
    b: &[f32],
    d_out: usize,
    j0: usize,
    y: &mut [f32],
    relu: bool,
) {
    let mut r0 = 0;
    while r0 + MR <= n {
        tile::<M, MR, NR>(x, d_in, r0, w, b, d_out, j0, y, relu);
        r0 += MR;
    }
    while r0 < n {
        tile::<M, 1, NR>(x, d_in, r0, w, b, d_out, j0, y, relu);
        r0 += 1;
    }
}

/// Rows `r0..r0 + MR`, columns `j0..j0 + NR`: `MR × NR` accumulators (registers), one pass over
/// `k`, each step one row of `W` times `MR` broadcast inputs.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn tile<M: Madd, const MR: usize, const NR: usize>(
    x: &[f32],
    d_in: usize,
    r0: usize,
    w: &[f32],
    b: &[f32],
    d_out: usize,
    j0: usize,
    y: &mut [f32],
    relu: bool,
) {
    let bias: [f32; NR] = b[j0..j0 + NR].try_into().expect("NR columns");
    let mut acc = [bias; MR];
    let xs: [&[f32]; MR] = std::array::from_fn(|i| &x[(r0 + i) * d_in..][..d_in]);
    for k in 0..d_in {
        let wk: &[f32; NR] = w[k * d_out + j0..][..NR].try_into().expect("NR columns");
        for (acc_row, xr) in acc.iter_mut().zip(&xs) {
            let xv = xr[k];
            for (a, &wv) in acc_row.iter_mut().zip(wk) {
                *a = M::madd(xv, wv, *a);
            }
        }
    }
    for (i, acc_row) in acc.iter().enumerate() {
        let out: &mut [f32; NR] = (&mut y[(r0 + i) * d_out + j0..][..NR]).try_into().expect("NR columns");
        for (o, &a) in out.iter_mut().zip(acc_row) {
            *o = if relu { a.max(0.0) } else { a };
        }
    }
}

/// Textbook triple loops (`for row, for column, for k`), the baseline the benchmark compares
/// against and the parity oracle of the tests. Same results as [`Isa::Portable`], bit for bit.
pub mod reference {
    use super::{KernelError, ModelDims, Scratch, W, check};

    #[allow(clippy::too_many_arguments)]
    fn dense(x: &[f32], n: usize, d_in: usize, w: &[f32], b: &[f32], d_out: usize, y: &mut [f32], relu: bool) {
        for r in 0..n {
            for j in 0..d_out {
                let mut sum = b[j];
                for k in 0..d_in {
                    sum += x[r * d_in + k] * w[k * d_out + j];
                }
                y[r * d_out + j] = if relu { sum.max(0.0) } else { sum };
            }
        }
    }

    /// Like [`super::forward`].
    pub fn forward(
        dims: &ModelDims,
        weights: &[f32],
        obs: &[f32],
        n: usize,
        scratch: &mut Scratch,
        out_logits: &mut [f32],
        out_mean: &mut [f32],
    ) -> Result<(), KernelError> {
        let (o, h, c, d) = (dims.obs as usize, dims.hidden as usize, dims.choices as usize, dims.drive as usize);
        super::check_weights(dims, weights)?;
        check("obs", n * o, obs.len())?;
        check("out_logits", n * c, out_logits.len())?;
        check("out_mean", n * d, out_mean.len())?;
        let w = |k: W| &weights[dims.tensor(k).range()];
        let h1 = super::grow(&mut scratch.h1, n * h);
        dense(obs, n, o, w(W::ActorL1Weight), w(W::ActorL1Bias), h, h1, true);
        let h2 = super::grow(&mut scratch.h2, n * h);
        dense(h1, n, h, w(W::ActorL2Weight), w(W::ActorL2Bias), h, h2, true);
        dense(h2, n, h, w(W::ActorTaskWeight), w(W::ActorTaskBias), c, out_logits, false);
        dense(h2, n, h, w(W::ActorDriveWeight), w(W::ActorDriveBias), d, out_mean, false);
        Ok(())
    }
}

/// Validates the policy-output buffers of `n` rows; returns `(choices, drive)`.
fn check_policy(
    dims: &ModelDims,
    n: usize,
    logits: &[f32],
    mean: &[f32],
    log_std: &[f32],
    mask: &[u8],
) -> Result<(usize, usize), KernelError> {
    let (c, d) = (dims.choices as usize, dims.drive as usize);
    if c == 0 {
        return Err(KernelError::NoChoices);
    }
    check("logits", n * c, logits.len())?;
    check("mean", n * d, mean.len())?;
    check("log_std", d, log_std.len())?;
    check("mask", n * c, mask.len())?;
    Ok((c, d))
}

/// One row's mask with the "no allowed choice ⇒ wait (the last) is allowed" rule applied.
#[derive(Clone, Copy)]
struct Allowed<'a> {
    mask: &'a [u8],
    any: bool,
}

impl<'a> Allowed<'a> {
    fn new(mask: &'a [u8]) -> Self {
        Self { mask, any: mask.iter().any(|&m| m != 0) }
    }

    fn get(self, c: usize) -> bool {
        if self.any { self.mask[c] != 0 } else { c + 1 == self.mask.len() }
    }
}

/// Max over the allowed logits and `ln Σ_allowed exp(l − max)`.
fn masked_lse(logits: &[f32], allowed: Allowed) -> (f32, f32) {
    let mut max = f32::NEG_INFINITY;
    for (c, &l) in logits.iter().enumerate() {
        if allowed.get(c) && l > max {
            max = l;
        }
    }
    let mut sum = 0.0f32;
    for (c, &l) in logits.iter().enumerate() {
        if allowed.get(c) {
            sum += (l - max).exp();
        }
    }
    (max, sum.ln())
}

/// Uniform in `[0, 1)` with 24 random bits.
fn uniform_f32<R: Rng + ?Sized>(rng: &mut R) -> f32 {
    (rng.next_u32() >> 8) as f32 * (1.0 / (1u32 << 24) as f32)
}

/// Samples one action per row: a task choice from the softmax of the allowed logits (`mask` is
/// `[n, choices]`, 1 = allowed; a row with none allowed allows only the last choice, "wait") and
/// a drive `mean + exp(log_std) · N(0, 1)` (unsquashed). `n` is `out_choice.len()`; writes
/// `out_drive` `[n, drive]`, `out_logp` `[n]` = `log π(choice)` and `out_drive_logp` `[n]` =
/// `Σ log p(drive)` ([`drive::log_prob`]).
#[allow(clippy::too_many_arguments)]
pub fn sample<R: Rng + ?Sized>(
    dims: &ModelDims,
    logits: &[f32],
    mean: &[f32],
    log_std: &[f32],
    mask: &[u8],
    rng: &mut R,
    out_choice: &mut [u32],
    out_drive: &mut [f32],
    out_logp: &mut [f32],
    out_drive_logp: &mut [f32],
) -> Result<(), KernelError> {
    let n = out_choice.len();
    let (c, d) = check_policy(dims, n, logits, mean, log_std, mask)?;
    check("out_drive", n * d, out_drive.len())?;
    check("out_logp", n, out_logp.len())?;
    check("out_drive_logp", n, out_drive_logp.len())?;
    let std: Vec<f32> = log_std.iter().map(|s| s.exp()).collect();
    let mut weight = vec![0.0f32; c]; // one row's exp(l − max), 0 where masked
    for r in 0..n {
        let l = &logits[r * c..][..c];
        let allowed = Allowed::new(&mask[r * c..][..c]);
        let mut max = f32::NEG_INFINITY;
        for (k, &lk) in l.iter().enumerate() {
            if allowed.get(k) {
                max = max.max(lk);
            }
        }
        let mut total = 0.0f32;
        for (k, (p, &lk)) in weight.iter_mut().zip(l).enumerate() {
            *p = if allowed.get(k) { (lk - max).exp() } else { 0.0 };
            total += *p;
        }
        // Inverse CDF; rounding can leave `u` at or past the last partial sum, hence the default
        // to the last choice of nonzero weight (the max has weight 1, so there is one).
        let u = uniform_f32(rng) * total;
        let mut cum = 0.0f32;
        let mut pick = None;
        let mut last = c - 1;
        for (k, &p) in weight.iter().enumerate() {
            if p > 0.0 {
                last = k;
                cum += p;
                if u < cum {
                    pick = Some(k);
                    break;
                }
            }
        }
        let k = pick.unwrap_or(last);
        out_choice[r] = k as u32;
        out_logp[r] = l[k] - max - total.ln();
        let mut drive_logp = 0.0f32;
        for (((a, &m), &s), &ls) in out_drive[r * d..][..d].iter_mut().zip(&mean[r * d..][..d]).zip(&std).zip(log_std) {
            let z: f32 = rng.sample(StandardNormal);
            *a = m + s * z;
            drive_logp += drive::log_prob(*a as f64, m as f64, ls as f64) as f32;
        }
        out_drive_logp[r] = drive_logp;
    }
    Ok(())
}

/// The policy without sampling, for evaluation: the allowed choice of largest logit (the first on
/// a tie; "wait" where none is allowed) and the expected executed drive command
/// ([`drive::executed_mean`]: the mean of the clipped Gaussian, which is the mean μ itself
/// wherever σ is small against the distance to the bounds). `out_logp` gets the log-likelihood
/// of that action, as [`log_prob`] would.
#[allow(clippy::too_many_arguments)]
pub fn deterministic(
    dims: &ModelDims,
    logits: &[f32],
    mean: &[f32],
    log_std: &[f32],
    mask: &[u8],
    out_choice: &mut [u32],
    out_drive: &mut [f32],
    out_logp: &mut [f32],
) -> Result<(), KernelError> {
    let n = out_choice.len();
    let (c, _) = check_policy(dims, n, logits, mean, log_std, mask)?;
    check("out_drive", mean.len(), out_drive.len())?;
    check("out_logp", n, out_logp.len())?;
    let d = log_std.len();
    for r in 0..n {
        let l = &logits[r * c..][..c];
        let allowed = Allowed::new(&mask[r * c..][..c]);
        let (max, lse) = masked_lse(l, allowed);
        let k = (0..c).find(|&k| allowed.get(k) && l[k] == max).unwrap_or(c - 1);
        out_choice[r] = k as u32;
        let mut drive_logp = 0.0f64;
        for ((a, &m), &ls) in out_drive[r * d..][..d].iter_mut().zip(&mean[r * d..][..d]).zip(log_std) {
            let u = drive::executed_mean(m as f64, ls as f64);
            *a = u as f32;
            drive_logp += drive::log_prob(u, m as f64, ls as f64);
        }
        out_logp[r] = l[k] - max - lse + drive_logp as f32;
    }
    Ok(())
}

/// Log-density of given actions (`choice` `[n]`, `drive` `[n, drive]`) under the masked policy:
/// `log π(choice) + Σ log p(drive)` ([`drive::log_prob`]), the drive term only in rows where
/// `steered` (`[n]`, 0/1) is 1 or `steered` is `None`; `−∞` for a masked-out choice.
#[allow(clippy::too_many_arguments)]
pub fn log_prob(
    dims: &ModelDims,
    logits: &[f32],
    mean: &[f32],
    log_std: &[f32],
    mask: &[u8],
    choice: &[u32],
    drive: &[f32],
    steered: Option<&[u8]>,
    out_logp: &mut [f32],
) -> Result<(), KernelError> {
    let n = choice.len();
    let (c, d) = check_policy(dims, n, logits, mean, log_std, mask)?;
    check("drive", n * d, drive.len())?;
    check("out_logp", n, out_logp.len())?;
    if let Some(s) = steered {
        check("steered", n, s.len())?;
    }
    if let Some((row, &k)) = choice.iter().enumerate().find(|(_, k)| **k as usize >= c) {
        return Err(KernelError::Choice { row, choice: k, choices: c });
    }
    for r in 0..n {
        let l = &logits[r * c..][..c];
        let allowed = Allowed::new(&mask[r * c..][..c]);
        let k = choice[r] as usize;
        let cat = if allowed.get(k) {
            let (max, lse) = masked_lse(l, allowed);
            l[k] - max - lse
        } else {
            f32::NEG_INFINITY
        };
        if steered.is_some_and(|s| s[r] == 0) {
            out_logp[r] = cat;
            continue;
        }
        let drive_logp: f32 = drive[r * d..][..d]
            .iter()
            .zip(&mean[r * d..][..d])
            .zip(log_std)
            .map(|((&a, &m), &ls)| drive::log_prob(a as f64, m as f64, ls as f64) as f32)
            .sum();
        out_logp[r] = cat + drive_logp;
    }
    Ok(())
}
