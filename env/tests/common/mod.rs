//! Helpers shared by the integration tests: scenario parsing, a one-environment driver and
//! reward-term lookup by name.
#![allow(dead_code)]

use sitecrew_env::{Actions, Buffers, N_TERMS, Scenario, TERM_NAMES, VecEnv};

/// `v·dt` at full forward speed with the default robot model: 0.26 m/s × 0.2 s.
pub const STEP_M: f32 = 0.26 * 0.2;

/// Parses and validates scenario TOML, panicking with the scenario error's message.
pub fn parse(text: &str) -> Scenario {
    Scenario::from_toml(text, "test").unwrap_or_else(|e| panic!("test scenario refused: {e}\n{text}"))
}

/// Index of a reward term in `TERM_NAMES`.
pub fn term(name: &str) -> usize {
    TERM_NAMES.iter().position(|n| *n == name).unwrap_or_else(|| panic!("no reward term `{name}`"))
}

/// Asserts `got` is within `tol` of `want`.
#[track_caller]
pub fn close(got: f32, want: f32, tol: f32, what: &str) {
    assert!((got - want).abs() <= tol, "{what}: got {got}, want {want} (±{tol})");
}

/// One environment (or a few), its buffers and its action arrays.
pub struct Sim {
    pub env: VecEnv,
    pub buf: Buffers,
    pub choice: Vec<u32>,
    pub drive: Vec<f32>,
    /// Steps taken since construction.
    pub steps: u32,
}

impl Sim {
    /// A single-environment VecEnv, reset.
    pub fn new(scenario: Scenario, seed: u64) -> Self {
        Self::with_envs(scenario, 1, seed)
    }

    /// `num_envs` environments, reset.
    pub fn with_envs(scenario: Scenario, num_envs: usize, seed: u64) -> Self {
        let mut env = VecEnv::new(scenario, num_envs, seed).expect("test scenario builds");
        let dims = env.dims();
        let mut buf = Buffers::new(&dims);
        env.reset(&mut buf.out()).expect("buffers sized from dims");
        let choice = vec![(dims.choices - 1) as u32; dims.agents()];
        let drive = vec![0.0; dims.agents() * dims.drive];
        Self { env, buf, choice, drive, steps: 0 }
    }

    /// The wait choice (K).
    pub fn wait(&self) -> u32 {
        (self.env.dims().choices - 1) as u32
    }

    /// Steps env 0 with one `(choice, [v, ω])` per robot.
    pub fn step(&mut self, acts: &[(u32, [f32; 2])]) {
        assert_eq!(acts.len(), self.env.dims().agents());
        for (a, (c, d)) in acts.iter().enumerate() {
            self.choice[a] = *c;
            self.drive[2 * a] = d[0];
            self.drive[2 * a + 1] = d[1];
        }
        self.env.step(Actions { choice: &self.choice, drive: &self.drive }, &mut self.buf.out()).expect("buffers sized from dims");
        self.steps += 1;
    }

    /// Reward terms of agent `a` after the last step.
    pub fn terms(&self, a: usize) -> [f32; N_TERMS] {
        self.buf.terms[a * N_TERMS..(a + 1) * N_TERMS].try_into().expect("N_TERMS terms")
    }

    /// One named reward term of agent `a` after the last step.
    pub fn term(&self, a: usize, name: &str) -> f32 {
        self.terms(a)[term(name)]
    }

    /// Action mask of agent `a` after the last step.
    pub fn mask(&self, a: usize) -> &[u8] {
        let c = self.env.dims().choices;
        &self.buf.mask[a * c..(a + 1) * c]
    }

    /// Observation of agent `a` after the last step.
    pub fn obs(&self, a: usize) -> &[f32] {
        let o = self.env.dims().obs;
        &self.buf.obs[a * o..(a + 1) * o]
    }
}
