//! Random sites nobody tuned for: [`random_site`] draws a valid scenario — footprint, the three
//! areas, static obstacles, moving obstacles, robots of every role — from a seed, and
//! [`solvable_site`] keeps drawing until the oracle solves it.
//!
//! The layout follows the paper's site: material on the left, the wall being built on the right
//! with the monitor area beyond it, the obstacles in the band between; everything else (sizes,
//! positions, how many, how fast) is drawn.

use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

use crate::config::Scenario;
use crate::error::ScenarioError;
use crate::policy::{self, Policy, oracle::OraclePolicy};

/// What to draw.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SiteSpec {
    /// Robots (at least 3: one of each role).
    pub robots: usize,
    /// Bricks of the wall.
    pub bricks: u32,
    /// Moving obstacles (a walking worker first, then forklifts).
    pub moving: usize,
}

impl Default for SiteSpec {
    fn default() -> Self {
        Self { robots: 4, bricks: 2, moving: 1 }
    }
}

/// A random valid site drawn from `seed`, as TOML text (every key the scenario needs).
pub fn random_site(seed: u64, spec: SiteSpec) -> Result<String, ScenarioError> {
    if !(3..=12).contains(&spec.robots) {
        return Err(invalid("robots", format!("must be in 3..=12, got {}", spec.robots)));
    }
    if !(1..=16).contains(&spec.bricks) {
        return Err(invalid("bricks", format!("must be in 1..=16, got {}", spec.bricks)));
    }
    if spec.moving > 3 {
        return Err(invalid("moving", format!("at most 3, got {}", spec.moving)));
    }
    let mut rng = Pcg64Mcg::seed_from_u64(seed ^ 0x0005_17E5_17E5);
    let mut u = |lo: f32, hi: f32| if hi > lo { rng.random_range(lo..hi) } else { lo };
    let r2 = |x: f32| (x * 100.0).round() / 100.0;
    let per_course = spec.bricks.min(4);
    let courses = spec.bricks.div_ceil(per_course);
    let wall = per_course as f32 * 0.5 + if courses > 1 { 0.25 } else { 0.0 };
    let width = r2(u(8.0, 12.0).max(wall + 7.0));
    let height = r2(u(6.0, 8.0));
    let material = [0.3, 0.4, r2(u(1.2, 1.8)), r2(height - 0.4)];
    let ex_x0 = r2(u(0.5 * width, 0.6 * width).min(width - 0.6 - wall - 0.4));
    let ex_y0 = r2(u(0.8, 1.4));
    let execution = [ex_x0, ex_y0, r2(width - 0.4), r2(ex_y0 + u(2.0, 2.6))];
    let mon_y0 = r2(execution[3] + u(0.9, 1.4));
    let monitor = [ex_x0, mon_y0.min(height - 1.4), r2(width - 0.4), r2((mon_y0 + 1.0).min(height - 0.4))];
    // The band between material and wall holds the static obstacles.
    let (band_x0, band_x1) = (material[2] + 0.8, ex_x0 - 0.5);
    let mut text = format!(
        "# Drawn by `sitecrew scenarios new --seed {seed} --robots {} --bricks {} --moving {}`.\n\
         name = \"generated-{seed}\"\n\
         description = \"a random site: {} robots, {} bricks, {} moving obstacles\"\n\
         dt = 0.2\nmax_duration_s = {}\n\n[site]\nwidth = {width}\nheight = {height}\n\
         material_area = {material:?}\nexecution_area = {execution:?}\nmonitor_area = {monitor:?}\n",
        spec.robots,
        spec.bricks,
        spec.moving,
        spec.robots,
        spec.bricks,
        spec.moving,
        120 + 60 * spec.bricks.saturating_sub(1),
    );
    let n_obstacles = 2 + (u(0.0, 3.0) as usize);
    for k in 0..n_obstacles {
        // Clear of the rows where the robots start (0.5 m from the lower and upper walls).
        let (shape, half_x, half_y) = if u(0.0, 1.0) < 0.5 {
            let r = r2(u(0.15, 0.3));
            (format!("radius = {r}"), r, r)
        } else {
            let (w, h) = (r2(u(0.2, 0.6)), r2(u(0.4, 1.4)));
            (format!("size = [{w}, {h}]"), 0.5 * w, 0.5 * h)
        };
        let cx = r2(u(band_x0 + half_x, band_x1 - half_x));
        let cy = r2(u(1.0 + half_y, height - 1.0 - half_y));
        text.push_str(&format!("\n[[site.obstacles]]\nlabel = \"obstacle {k}\"\ncenter = [{cx}, {cy}]\n{shape}\n"));
    }
    for k in 0..spec.moving {
        if k == 0 {
            // A worker walking a loop through the band.
            let (x0, x1) = (r2(u(band_x0, band_x0 + 1.0)), r2(u(band_x1 - 1.0, band_x1).max(band_x0 + 1.2)));
            let (y0, y1) = (r2(u(1.3, 2.0)), r2(u(height - 2.0, height - 1.3)));
            text.push_str(&format!(
                "\n[[site.moving_obstacles]]\nlabel = \"worker\"\nradius = 0.25\nspeed = {}\n\
                 waypoints = [[{x0}, {y0}], [{x1}, {y0}], [{x1}, {y1}], [{x0}, {y1}]]\n",
                r2(u(0.2, 0.4))
            ));
        } else {
            // A forklift going back and forth across the site.
            let x = r2(u(band_x0, band_x1));
            text.push_str(&format!(
                "\n[[site.moving_obstacles]]\nlabel = \"forklift\"\nsize = [1.0, 0.6]\nspeed = {}\n\
                 waypoints = [[{x}, 1.4], [{x}, {}]]\n",
                r2(u(0.3, 0.5)),
                r2(height - 1.4)
            ));
        }
    }
    // Roles: one of each, then deliverymen and bricklayers (the busiest), then inspectors.
    let cycle = ["deliveryman", "bricklayer", "inspector", "deliveryman", "bricklayer", "inspector"];
    let starts = start_points(spec.robots, width, height, material, execution);
    for (i, (x, y)) in starts.into_iter().enumerate() {
        text.push_str(&format!("\n[[robots]]\nrole = \"{}\"\nstart = [{x}, {y}]\n", cycle[i % cycle.len()]));
    }
    text.push_str(&format!(
        "\n[schedule]\nbricks = {}\nbricks_per_course = {per_course}\ncandidates = {}\nmasking = true\n\n\
         [scan]\nenabled = true\nrays = 24\nfov_deg = 360.0\nmax_range = 3.5\n\n\
         [collision]\non_collision = \"terminate\"\n",
        spec.bricks,
        (spec.bricks as usize).clamp(4, 6),
    ));
    Scenario::from_toml(&text, &format!("generated site (seed {seed})"))?;
    Ok(text)
}

/// Start points spread along the site's lower and upper edges, clear of the areas' corners.
fn start_points(n: usize, width: f32, height: f32, material: [f32; 4], execution: [f32; 4]) -> Vec<(f32, f32)> {
    let x0 = material[2] + 0.5;
    let x1 = width - 0.6;
    let per_row = n.div_ceil(2);
    let step = ((x1 - x0) / per_row as f32).max(0.6);
    (0..n)
        .map(|i| {
            let (row, k) = (i % 2, i / 2);
            let x = x0 + step * (k as f32 + 0.5);
            let y = if row == 0 { 0.5_f32.min(execution[1] - 0.3) } else { height - 0.5 };
            ((x * 100.0).round() / 100.0, (y * 100.0).round() / 100.0)
        })
        .collect()
}

fn invalid(key: &str, reason: String) -> ScenarioError {
    ScenarioError::Invalid { key: key.to_string(), reason }
}

/// The first site drawn from `seed`, `seed + 1`, … (at most `tries`) on which the oracle
/// succeeds in at least `min_success` of `episodes` seeded episodes: its TOML text, the seed it
/// came from and the oracle's success rate.
pub fn solvable_site(
    seed: u64,
    spec: SiteSpec,
    episodes: u64,
    min_success: f64,
    tries: u64,
) -> Result<(String, u64, f64), ScenarioError> {
    let mut best = 0.0;
    for s in seed..seed + tries.max(1) {
        let text = match random_site(s, spec) {
            Ok(t) => t,
            Err(ScenarioError::Invalid { .. }) => continue,
            Err(e) => return Err(e),
        };
        let scenario = Scenario::from_toml(&text, "generated site")?;
        let make = |_: u64| -> Box<dyn Policy + Send> { Box::new(OraclePolicy::default()) };
        let runs = policy::run_episodes(&scenario, 0..episodes, &make)
            .map_err(|e| invalid("generated site", e.to_string()))?;
        let rate = runs.iter().filter(|m| m.success()).count() as f64 / runs.len().max(1) as f64;
        if rate >= min_success {
            return Ok((text, s, rate));
        }
        best = f64::max(best, rate);
    }
    Err(invalid(
        "seed",
        format!(
            "no site drawn from seeds {seed}..{} lets the oracle succeed in {:.0}% of {episodes} episodes (best {:.0}%)",
            seed + tries.max(1),
            100.0 * min_success,
            100.0 * best
        ),
    ))
}
