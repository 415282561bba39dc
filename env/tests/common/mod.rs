//! Helpers shared by the integration tests: scenario parsing, a one-environment driver and
//! reward-term lookup by name.
#![allow(dead_code)]

use sitecrew_env::{Actions, Buffers, N_TERMS, Scenario, TERM_NAMES, VecEnv};

/// `v·dt` at full forward speed with the default robot model: 0.26 m/s × 0.2 s.
pub const STEP_M: f32 = 0.26 * 0.2;

/// The `[site]` table of the 8 × 6 m test site: material area at (0.5, 0.5) (pick point
/// P = (0.7, 0.7)), execution area [4.0, 4.5] × [1.0, 2.0], monitor area at (6.0, 4.5). Its
/// obstacles, if any, follow it as `[[site.obstacles]]`.
pub const SITE_8X6: &str = "[site]
width = 8.0
height = 6.0
material_area = [0.5, 0.5, 0.8, 0.8]
execution_area = [4.0, 1.0, 4.5, 2.0]
monitor_area = [6.0, 4.5, 6.3, 4.8]";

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
        let dr = self.env.dims().drive;
        for (a, (c, d)) in acts.iter().enumerate() {
            self.choice[a] = *c;
            self.drive[dr * a..dr * (a + 1)].copy_from_slice(&d[..dr]);
        }
        self.env
            .step(Actions { choice: &self.choice, drive: &self.drive }, &mut self.buf.out())
            .expect("buffers sized from dims");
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

/// The reward weights every env-level test starts from, as `(key, value)`: all terms that are
/// not under test are switched off, so a term read from `buf.terms` has exactly one cause.
pub const BASE_WEIGHTS: [(&str, f32); 22] = [
    ("logic_followed", 1.0),      // a
    ("logic_wrong_order", 0.5),   // b
    ("logic_no_task", 0.2),       // c
    ("idle_weight", 0.0),         // d
    ("idle_threshold", 0.5),      // e
    ("progress", 1.0),            // r^h weight
    ("same_goal", 0.05),          // r^o
    ("obstacle", 0.0),            // r^ob
    ("obstacle_distance", 0.2),   // r^ob range
    ("mover", 0.0),               // r^ob of moving obstacles
    ("mover_margin", 0.3),        // its gap
    ("robot", 0.0),               // r^ob of other robots
    ("robot_margin", 0.1),        // its gap
    ("unique_goal", 0.75),        // f
    ("occupied_goal", 0.5),       // g
    ("collision", 5.0),           // h
    ("distance_weight", 0.0),     // i
    ("distance_threshold", 1.25), // j
    ("time_weight", 0.0),         // r_time
    ("travel_weight", 0.0),       // r_travel
    ("idle_travel_weight", 0.0),  // r_travel without a task
    ("shaping_gamma", 1.0),       // γ of the trained r^h: the reward is then Σ terms
];

/// A `[rewards]` table: [`BASE_WEIGHTS`] with `overrides` replacing values by key.
pub fn rewards(overrides: &[(&str, f32)]) -> String {
    let mut s = String::from("[rewards]\n");
    for (k, v) in BASE_WEIGHTS {
        let v = overrides.iter().find(|(o, _)| *o == k).map_or(v, |(_, o)| *o);
        s.push_str(&format!("{k} = {v:?}\n"));
    }
    for (k, _) in overrides {
        assert!(BASE_WEIGHTS.iter().any(|(b, _)| b == k), "unknown reward key {k}");
    }
    s
}

/// The "far" site used by the reward tests (8 × 6 m, no obstacles, no start jitter).
///
/// Every goal is fixed because each area is too small to draw from (`uniform(lo, hi)` returns
/// `lo` when `hi ≤ lo`; the margin is robot.radius = 0.2):
/// - pick point P = material_area (x0, y0) + 0.2 = (0.7, 0.7);
/// - wall origin = (ex.x0 + 0.2, ex.y0 + standoff 0.45 + 0.2) = (4.2, 1.65); the one brick's centre
///   is half a brick (0.25) along: (4.45, 1.65); lay goal L = (4.45, 1.65 − 0.45) = (4.45, 1.2);
///   staging point S = (4.45, 1.65 + 0.45) = (4.45, 2.1);
/// - inspection viewpoint V = monitor_area (x0, y0) + 0.2 = (6.2, 4.7).
///
/// Robots: 0 bricklayer at (4.45, 0.5) facing +y (0.7 m below L), 1 deliveryman at (0.7, 1.7)
/// facing −y (1.0 m above P), 2 inspector at (6.2, 3.7) facing +y (1.0 m below V).
/// Tasks: 0 deliver, 1 lay, 2 inspect.
pub fn far(max_duration_s: f32, schedule: &str, rewards: &str, extra: &str) -> String {
    format!(
        r#"
name = "far"
dt = 0.2
max_duration_s = {max_duration_s:?}

{SITE_8X6}

[robot]
start_jitter = 0.0

[[robots]]
role = "bricklayer"
start = [4.45, 0.5]
heading_deg = 90.0

[[robots]]
role = "deliveryman"
start = [0.7, 1.7]
heading_deg = -90.0

[[robots]]
role = "inspector"
start = [6.2, 3.7]
heading_deg = 90.0

[schedule]
bricks = 1
candidates = 4
{schedule}

{rewards}

{extra}
"#
    )
}

/// Two robots head on (8 × 6 m, no obstacles, no start jitter): 0 bricklayer at (2.0, 3.0)
/// facing +x, 1 deliveryman `gap` metres of outline ahead of it facing it, 2 inspector out of
/// the way at (6.0, 3.5); `collision` lines go into the `[collision]` table.
pub fn head_on(gap: f32, max_duration_s: f32, on_collision: &str, collision: &str, rewards: &str) -> String {
    format!(
        r#"
name = "head-on"
max_duration_s = {max_duration_s:?}
{SITE_8X6}
[robot]
start_jitter = 0.0
[[robots]]
role = "bricklayer"
start = [2.0, 3.0]
heading_deg = 0.0
[[robots]]
role = "deliveryman"
start = [{x:?}, 3.0]
heading_deg = 180.0
[[robots]]
role = "inspector"
start = [6.0, 3.5]
heading_deg = 0.0
[schedule]
bricks = 1
[collision]
on_collision = "{on_collision}"
{collision}
{rewards}
"#,
        x = 2.0 + 0.4 + gap
    )
}

/// The "near" site: every robot starts 0.05 m from each goal it will need, so with zero service
/// times the whole schedule is done in four steps without driving.
///
/// Lay goal L = (4.45, 1.2) and staging point S = (4.45, 2.1) as in [`far`]; the material area
/// [4.25, 2.0, 4.35, 2.1] puts the pick point P at (4.25 + 0.2, 2.0 + 0.2) = (4.45, 2.2);
/// V = (6.2, 4.7). Robots: 0 bricklayer at (4.45, 1.25), 1 deliveryman at (4.45, 2.15) (0.05 m
/// from both P and S), 2 inspector at (6.2, 4.65). The goal tolerance is 0.12 m.
pub fn near(max_duration_s: f32, schedule: &str, rewards: &str, extra: &str) -> String {
    format!(
        r#"
name = "near"
dt = 0.2
max_duration_s = {max_duration_s:?}

[site]
width = 8.0
height = 6.0
material_area = [4.25, 2.0, 4.35, 2.1]
execution_area = [4.0, 1.0, 4.5, 2.0]
monitor_area = [6.0, 4.5, 6.3, 4.8]

[robot]
start_jitter = 0.0

[[robots]]
role = "bricklayer"
start = [4.45, 1.25]
heading_deg = 0.0

[[robots]]
role = "deliveryman"
start = [4.45, 2.15]
heading_deg = 0.0

[[robots]]
role = "inspector"
start = [6.2, 4.65]
heading_deg = 0.0

[schedule]
bricks = 1
candidates = 4
{schedule}

{rewards}

{extra}
"#
    )
}

/// Allowed choice for robot `a`: slot 0 when the mask allows it, else wait.
pub fn first_allowed(sim: &Sim, a: usize) -> u32 {
    if sim.mask(a)[0] != 0 { 0 } else { sim.wait() }
}
