//! The actor's inference kernel on the typical batch: 256 envs × 3 robots = 768 rows, obs 78,
//! hidden 64, choices 5, drive 2. Compares the reference triple loop ("naive") with every tile
//! version this CPU runs, and times sampling and a whole step (forward + sample). Throughput is
//! in rows, so criterion's "elem/s" is rows per second (ns/row = 1e9 / it).
//!
//! `CARGO_TARGET_DIR=/work/target-actor cargo bench -p sitecrew-actor --bench kernel`

use std::hint::black_box;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;
use sitecrew_actor::kernel::{self, Isa, Scratch, reference};
use sitecrew_ipc_schema::{ModelDims, Tensor};

const DIMS: ModelDims = ModelDims { obs: 78, state: 55, hidden: 64, choices: 5, drive: 2 };
const N: usize = 768;

struct Batch {
    weights: Vec<f32>,
    obs: Vec<f32>,
    mask: Vec<u8>,
    logits: Vec<f32>,
    mean: Vec<f32>,
    choice: Vec<u32>,
    drive: Vec<f32>,
    logp: Vec<f32>,
    drive_logp: Vec<f32>,
}

impl Batch {
    fn new() -> Self {
        let mut rng = Pcg64Mcg::seed_from_u64(1);
        let mut uniform = |len: usize, a: f32| -> Vec<f32> { (0..len).map(|_| rng.random_range(-a..a)).collect() };
        let weights = uniform(DIMS.total_len(), 0.2);
        let obs = uniform(N * DIMS.obs as usize, 1.0);
        let (c, d) = (DIMS.choices as usize, DIMS.drive as usize);
        let mask = (0..N * c).map(|i| u8::from(i % 3 != 1 || i % c == c - 1)).collect();
        Self {
            weights,
            obs,
            mask,
            logits: vec![0.0; N * c],
            mean: vec![0.0; N * d],
            choice: vec![0; N],
            drive: vec![0.0; N * d],
            logp: vec![0.0; N],
            drive_logp: vec![0.0; N],
        }
    }

    fn log_std(&self) -> &[f32] {
        &self.weights[DIMS.tensor(Tensor::LogStd).range()]
    }
}

fn bench(c: &mut Criterion) {
    let mut b = Batch::new();
    let isas = Isa::all_available();
    let best = Isa::detect();

    let mut g = c.benchmark_group("forward");
    g.throughput(Throughput::Elements(N as u64));
    let mut s = Scratch::new();
    g.bench_function("naive", |bench| {
        bench.iter(|| {
            reference::forward(&DIMS, &b.weights, black_box(&b.obs), N, &mut s, &mut b.logits, &mut b.mean).unwrap()
        })
    });
    for &isa in &isas {
        let mut s = Scratch::with_isa(isa);
        g.bench_function(BenchmarkId::new("tiled", format!("{isa:?}")), |bench| {
            bench.iter(|| {
                kernel::forward(&DIMS, &b.weights, black_box(&b.obs), N, &mut s, &mut b.logits, &mut b.mean).unwrap()
            })
        });
    }
    g.finish();

    let mut s = Scratch::new();
    kernel::forward(&DIMS, &b.weights, &b.obs, N, &mut s, &mut b.logits, &mut b.mean).unwrap();
    let log_std = b.log_std().to_vec();
    let mut g = c.benchmark_group("sample");
    g.throughput(Throughput::Elements(N as u64));
    let mut rng = Pcg64Mcg::seed_from_u64(2);
    g.bench_function("stochastic", |bench| {
        bench.iter(|| {
            kernel::sample(
                &DIMS,
                black_box(&b.logits),
                &b.mean,
                &log_std,
                &b.mask,
                &mut rng,
                &mut b.choice,
                &mut b.drive,
                &mut b.logp,
                &mut b.drive_logp,
            )
            .unwrap()
        })
    });
    g.bench_function("deterministic", |bench| {
        bench.iter(|| {
            kernel::deterministic(
                &DIMS,
                black_box(&b.logits),
                &b.mean,
                &log_std,
                &b.mask,
                &mut b.choice,
                &mut b.drive,
                &mut b.logp,
            )
            .unwrap()
        })
    });
    g.finish();

    // One actor step: policy forward, sample.
    let mut g = c.benchmark_group("step");
    g.throughput(Throughput::Elements(N as u64));
    for (name, naive, isa) in [("naive", true, Isa::Portable), ("tiled", false, best)] {
        let mut s = Scratch::with_isa(isa);
        let id = if naive { name.to_string() } else { format!("{name}/{isa:?}") };
        g.bench_function(id, |bench| {
            bench.iter(|| {
                let Batch { weights, obs, mask, logits, mean, choice, drive, logp, drive_logp } = &mut b;
                if naive {
                    reference::forward(&DIMS, weights, black_box(obs), N, &mut s, logits, mean).unwrap();
                } else {
                    kernel::forward(&DIMS, weights, black_box(obs), N, &mut s, logits, mean).unwrap();
                }
                kernel::sample(&DIMS, logits, mean, &log_std, mask, &mut rng, choice, drive, logp, drive_logp).unwrap();
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
