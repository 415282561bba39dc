//! Same seed and same actions → bit-identical outputs; another seed → different ones.

use sitecrew_env::{Actions, Buffers, Scenario, VecEnv};

/// SplitMix64: a tiny seeded generator for the action sequence.
struct Mix(u64);

impl Mix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [-1, 1].
    fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
    }
}

/// obs, state, mask, reward, terms, terminated, truncated.
type Snapshot = (Vec<u32>, Vec<u32>, Vec<u8>, Vec<u32>, Vec<u32>, Vec<u8>, Vec<u8>);

/// Every output buffer as raw bits, so NaN or −0.0 differences count too.
fn snapshot(b: &Buffers) -> Snapshot {
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    (
        bits(&b.obs),
        bits(&b.state),
        b.mask.clone(),
        bits(&b.reward),
        bits(&b.terms),
        b.terminated.clone(),
        b.truncated.clone(),
    )
}

/// Runs `steps` steps of `num_envs` default-scenario environments seeded with `seed`, with
/// actions drawn from `action_seed` (task choices anywhere in 0..=K, drives in [-1, 1]²).
/// Returns every step's snapshot and the number of episodes that ended.
fn run(seed: u64, action_seed: u64, num_envs: usize, steps: usize) -> (Vec<Snapshot>, usize) {
    let scenario = Scenario::embedded("default").expect("default loads");
    let mut env = VecEnv::new(scenario, num_envs, seed).expect("builds");
    let d = env.dims();
    let mut buf = Buffers::new(&d);
    env.reset(&mut buf.out()).expect("sized");
    let mut rng = Mix(action_seed);
    let mut choice = vec![0u32; d.agents()];
    let mut drive = vec![0f32; d.agents() * d.drive];
    let mut snaps = vec![snapshot(&buf)];
    let mut ended = 0;
    for _ in 0..steps {
        for c in choice.iter_mut() {
            *c = (rng.next() % d.choices as u64) as u32;
        }
        for x in drive.iter_mut() {
            *x = rng.unit();
        }
        env.step(Actions { choice: &choice, drive: &drive }, &mut buf.out()).expect("sized");
        ended += env.finished().len();
        snaps.push(snapshot(&buf));
    }
    (snaps, ended)
}

#[test]
fn same_seed_same_actions_is_bit_identical() {
    let (a, ended_a) = run(42, 7, 4, 300);
    let (b, ended_b) = run(42, 7, 4, 300);
    assert_eq!(a.len(), 301);
    for (step, (x, y)) in a.iter().zip(&b).enumerate() {
        assert!(x == y, "outputs differ at step {step}");
    }
    assert_eq!(ended_a, ended_b);
    // Random driving collides often: the run went through auto-resets, so they are covered too.
    assert!(ended_a > 0, "no episode ended in 300 random steps");
}

#[test]
fn different_seed_differs() {
    let (a, _) = run(42, 7, 4, 20);
    let (b, _) = run(43, 7, 4, 20);
    // Start jitter, headings and goals are drawn from the seed: the very first observation differs.
    assert!(a[0] != b[0], "seeds 42 and 43 gave the same reset");
    assert!(a.iter().zip(&b).filter(|(x, y)| x != y).count() == a.len());
}

#[test]
fn environments_of_one_batch_differ() {
    // Environment e draws from a stream seeded by (seed, e): two environments of one VecEnv
    // start differently.
    let scenario = Scenario::embedded("default").expect("default loads");
    let mut env = VecEnv::new(scenario, 2, 5).expect("builds");
    let d = env.dims();
    let mut buf = Buffers::new(&d);
    env.reset(&mut buf.out()).expect("sized");
    let per_env = d.n_robots * d.obs;
    assert_ne!(&buf.obs[..per_env], &buf.obs[per_env..2 * per_env]);
}
