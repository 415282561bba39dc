//! Policies without learning: [`random::RandomPolicy`], [`greedy::GreedyPolicy`] and
//! [`oracle::OraclePolicy`], and [`run_episodes`] to evaluate any [`Policy`] on fixed seeds.
//!
//! The baselines act through the same [`Actions`] a learned policy produces; greedy and oracle
//! may also read the environment's privileged state (the whole schedule, every robot's pose).
//! The oracle's makespan and distance are the bar learned policies are measured against.

pub mod greedy;
pub mod nav;
pub mod oracle;
pub mod random;

use crate::metrics::EpisodeMetrics;
use crate::vec_env::{Actions, Buffers, VecEnv};
use crate::{EnvError, Scenario};

/// Something that acts for every robot of every environment of a [`VecEnv`].
pub trait Policy {
    /// Short name, as accepted by `sitecrew eval --policy`.
    fn name(&self) -> &'static str;

    /// Called after every reset of environment `e` (the baselines drop per-episode plans).
    fn reset(&mut self, _env: &VecEnv, _e: usize) {}

    /// Writes one task choice and one drive command per robot, given the last step's outputs.
    fn act(&mut self, env: &VecEnv, out: &Buffers, choice: &mut [u32], drive: &mut [f32]);
}

/// The baselines by name: `random`, `greedy`, `oracle`.
pub fn baseline(name: &str, seed: u64) -> Option<Box<dyn Policy + Send>> {
    match name {
        "random" => Some(Box::new(random::RandomPolicy::new(seed))),
        "greedy" => Some(Box::new(greedy::GreedyPolicy::default())),
        "oracle" => Some(Box::new(oracle::OraclePolicy::default())),
        _ => None,
    }
}

/// Names accepted by [`baseline`].
pub const BASELINES: [&str; 3] = ["random", "greedy", "oracle"];

/// Runs one episode per seed in `seeds` (each in a fresh single-environment [`VecEnv`] seeded
/// with it) and returns their metrics in seed order. `make` builds the policy for each episode.
pub fn run_episodes(
    scenario: &Scenario,
    seeds: std::ops::Range<u64>,
    make: &(dyn Fn(u64) -> Box<dyn Policy + Send> + Sync),
) -> Result<Vec<EpisodeMetrics>, EnvError> {
    let site = std::sync::Arc::new(crate::Site::new(scenario.clone())?);
    let seeds: Vec<u64> = seeds.collect();
    let results = per_seed(&seeds, |seed| run_one(site.clone(), seed, make(seed)));
    Ok(results.expect("an evaluation thread panicked"))
}

/// `f` of every seed, in seed order, the seeds cut into one contiguous run per core; `Err` if
/// a thread panicked.
pub fn per_seed<T: Send>(seeds: &[u64], f: impl Fn(u64) -> T + Sync) -> std::thread::Result<Vec<T>> {
    let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1).min(seeds.len().max(1));
    let chunk = seeds.len().div_ceil(threads.max(1)).max(1);
    let f = &f;
    std::thread::scope(|s| {
        let handles: Vec<_> = seeds
            .chunks(chunk)
            .map(|part| s.spawn(move || part.iter().map(|&seed| f(seed)).collect::<Vec<T>>()))
            .collect();
        let mut out = Vec::with_capacity(seeds.len());
        for h in handles {
            out.extend(h.join()?);
        }
        Ok(out)
    })
}

/// Runs one episode of environment 0 of a fresh [`VecEnv`] seeded with `seed`.
pub fn run_one(site: std::sync::Arc<crate::Site>, seed: u64, mut policy: Box<dyn Policy + Send>) -> EpisodeMetrics {
    let mut env = VecEnv::from_site(site, 1, seed);
    run_env(&mut env, policy.as_mut())
}

/// Runs environment 0 of `env` (with a trace, if enabled) until its first episode ends.
pub fn run_env(env: &mut VecEnv, policy: &mut dyn Policy) -> EpisodeMetrics {
    let dims = env.dims();
    let mut buf = Buffers::new(&dims);
    let mut choice = vec![0u32; dims.agents()];
    let mut drive = vec![0f32; dims.agents() * dims.drive];
    env.reset(&mut buf.out()).expect("buffers are sized from the env's dims");
    policy.reset(env, 0);
    loop {
        policy.act(env, &buf, &mut choice, &mut drive);
        env.step(Actions { choice: &choice, drive: &drive }, &mut buf.out())
            .expect("buffers are sized from the env's dims");
        if env.finished().contains(&0) {
            return env.last_episode(0).clone();
        }
    }
}
