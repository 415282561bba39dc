//! `sitecrew render`: one episode of a policy — a baseline, or the learned policy of a training
//! checkpoint — drawn as an SVG picture, optionally animated (SMIL: the robots and moving
//! obstacles drive their recorded poses in a loop, in any browser, no script).
//!
//! [`render_svg`] draws a recorded [`Trace`] over its site, one layer after the other: the metre
//! grid, the three areas, the walls, static obstacles, moving obstacles (loop and path), the wall
//! being built with its goal points, every robot's path (coloured by role) from its start to its
//! end pose, the task events, and finally the legend and the title. It knows nothing about the
//! policy that produced the trace, so learned policies are drawn the same way.

use std::path::Path;

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use sitecrew_env::config::Rect;
use sitecrew_env::physics::WALL_THICKNESS;
use sitecrew_env::policy::{self, BASELINES, Policy};
use sitecrew_env::schedule::{Schedule, TaskKind};
use sitecrew_env::{EndReason, EpisodeMetrics, Role, Scenario, Site, Trace, TraceEvent, TraceKind, VecEnv};

/// Arguments of `sitecrew render`.
#[derive(Args)]
pub struct RenderArgs {
    /// Policy: random, greedy or oracle (default: oracle, unless --checkpoint is given).
    #[arg(long, conflicts_with = "checkpoint")]
    policy: Option<String>,
    /// A training checkpoint (`runs/<run>/latest.safetensors`): draw an episode of its learned policy
    /// (deterministic: the most likely task choice and the expected executed drive command).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Embedded scenario name or path to a scenario TOML file (default: the checkpoint's run's
    /// scenario, from the `run.json` beside it, else `default`).
    #[arg(long)]
    scenario: Option<String>,
    /// Seed of the episode.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output SVG file.
    #[arg(long, default_value = "episode.svg")]
    out: PathBuf,
    /// Animate the robots and moving obstacles along their recorded poses (SMIL, looped).
    #[arg(long)]
    animate: bool,
    /// Playback speed of the animation: simulated seconds per second.
    #[arg(long, default_value_t = 4.0)]
    speed: f32,
}

/// Runs `sitecrew render`.
pub fn run(args: RenderArgs) -> Result<()> {
    if !(args.speed.is_finite() && args.speed > 0.0) {
        bail!("--speed must be a positive number, got {}", args.speed);
    }
    let scenario = Scenario::load(&crate::eval::scenario_arg(args.scenario.as_deref(), args.checkpoint.as_deref())?)?;
    let name = scenario.name.clone();
    let (mut policy, who): (Box<dyn Policy>, String) = match &args.checkpoint {
        Some(path) => {
            let ckpt = crate::learned::Checkpoint::load(path)?;
            ckpt.check_fits(&scenario)?;
            let who = format!("learned v{}", ckpt.version);
            (Box::new(crate::learned::LearnedPolicy::new(std::sync::Arc::new(ckpt))), who)
        }
        None => {
            let name = args.policy.as_deref().unwrap_or("oracle");
            let p = policy::baseline(name, args.seed)
                .ok_or_else(|| anyhow!("unknown policy `{name}`: expected one of {}", BASELINES.join(", ")))?;
            (p, format!("policy {name}"))
        }
    };
    let mut env = VecEnv::new(scenario, 1, args.seed)?;
    env.enable_trace();
    let metrics = policy::run_env(&mut env, policy.as_mut());
    let trace = env.trace().filter(|t| t.complete).context("the episode ended without a complete trace")?;
    let title = format!("{name} · {who} · seed {}", args.seed);
    let speed = args.animate.then_some(args.speed);
    render_svg(env.site(), trace, &metrics, &title, speed, &args.out)?;
    println!("wrote {}: {}", args.out.display(), outcome(&metrics));
    Ok(())
}

/// Draws one recorded episode of `site` as an SVG picture at `path`.
///
/// `title` heads the picture (say, scenario, policy and seed); the episode's result from
/// `metrics` (success, makespan, collisions) follows it on the same line. With `speed`
/// (simulated seconds per second of playback), the robots and moving obstacles are animated
/// along their recorded poses in a loop.
pub fn render_svg(
    site: &Site,
    trace: &Trace,
    metrics: &EpisodeMetrics,
    title: &str,
    speed: Option<f32>,
    path: &Path,
) -> Result<()> {
    let layout = Layout::new(&site.scenario);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, layout.size).into_drawing_area();
        draw_all(&root, &layout, site, trace, metrics, title)
            .and_then(|()| root.present())
            .map_err(|e| anyhow!("could not draw the picture {}: {e}", path.display()))?;
    }
    if let Some(speed) = speed {
        let end = svg.rfind("</svg>").context("the drawn picture has no closing </svg>")?;
        svg.insert_str(end, &animation(&layout, site, trace, speed));
    }
    std::fs::write(path, svg).with_context(|| format!("could not write the picture {}", path.display()))
}

/// One line about how an episode went.
fn outcome(m: &EpisodeMetrics) -> String {
    let result = match m.end {
        EndReason::Done => "success",
        EndReason::Collision => "failed (collision)",
        EndReason::Timeout => "failed (timeout)",
        EndReason::Running => "unfinished",
    };
    let n = m.collision_count();
    let s = if n == 1 { "" } else { "s" };
    let v = m.logic_violations();
    let violations = match v {
        0 => String::new(),
        1 => ", 1 logic violation".into(),
        v => format!(", {v} logic violations"),
    };
    format!("{result}, makespan {:.1} s, {n} collision{s}{violations}", m.makespan_s)
}

type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;
type Drawn = Result<(), DrawingAreaErrorKind<std::io::Error>>;
type Px = (i32, i32);

/// Pixels per metre of site.
const SCALE: f32 = 80.0;
/// Height of the title band, pixels.
const TITLE_H: i32 = 62;
/// Left margin (room for the y tick labels), pixels.
const LEFT: i32 = 44;
/// Bottom margin (room for the x tick labels), pixels.
const BOTTOM: i32 = 40;
/// Width of the legend column, pixels.
const LEGEND_W: i32 = 245;
/// Height of one legend row, pixels.
const ROW_H: i32 = 19;

const INK: RGBColor = RGBColor(40, 40, 40);
const MUTED: RGBColor = RGBColor(110, 110, 110);
const GRID: RGBColor = RGBColor(228, 228, 228);
const WALL: RGBColor = RGBColor(70, 70, 70);
const OBSTACLE: RGBColor = RGBColor(150, 150, 150);
const MOVER: RGBColor = RGBColor(120, 120, 120);
const BRICK: RGBColor = RGBColor(178, 58, 48);
const MATERIAL: RGBColor = RGBColor(245, 150, 30);
const EXECUTION: RGBColor = RGBColor(50, 110, 220);
const MONITOR: RGBColor = RGBColor(40, 160, 70);
const COLLISION: RGBColor = RGBColor(225, 0, 0);
const VIOLATION: RGBColor = RGBColor(230, 90, 0);
const GOLD: RGBColor = RGBColor(250, 200, 20);

/// The colour of a role's paths, poses and goal points.
fn role_color(role: Role) -> RGBColor {
    match role {
        Role::Bricklayer => RGBColor(150, 75, 25),
        Role::Deliveryman => RGBColor(128, 50, 160),
        Role::Inspector => RGBColor(0, 135, 135),
    }
}

/// Where the site lies in the picture and how big the picture is.
struct Layout {
    /// Picture size, pixels.
    size: (u32, u32),
    /// Pixel of the site's origin (lower-left inner corner).
    origin: Px,
    /// Left edge of the legend column.
    legend_x: i32,
}

impl Layout {
    fn new(sc: &Scenario) -> Self {
        let wall = (WALL_THICKNESS * SCALE).round() as i32;
        let w = (sc.site.width * SCALE).round() as i32;
        let h = (sc.site.height * SCALE).round() as i32;
        let legend_x = LEFT + wall + w + wall + 24;
        let width = legend_x + LEGEND_W;
        let height = (TITLE_H + wall + h + wall + BOTTOM).max(TITLE_H + legend_rows() * ROW_H + 30);
        Self { size: (width as u32, height as u32), origin: (LEFT + wall, TITLE_H + wall + h), legend_x }
    }

    /// Pixel of site point `(x, y)` (metres, y up).
    fn px(&self, x: f32, y: f32) -> Px {
        (self.origin.0 + (x * SCALE).round() as i32, self.origin.1 - (y * SCALE).round() as i32)
    }

    /// Pixels of a length in metres.
    fn len(&self, m: f32) -> i32 {
        (m * SCALE).round() as i32
    }

    /// Pixels of a polyline, without repeats of the same pixel.
    fn polyline(&self, pts: impl IntoIterator<Item = (f32, f32)>) -> Vec<Px> {
        let mut out: Vec<Px> = Vec::new();
        for (x, y) in pts {
            let p = self.px(x, y);
            if out.last() != Some(&p) {
                out.push(p);
            }
        }
        out
    }
}

fn draw_all(root: &Area<'_>, lay: &Layout, site: &Site, trace: &Trace, metrics: &EpisodeMetrics, title: &str) -> Drawn {
    root.fill(&WHITE)?;
    draw_grid(root, lay, &site.scenario)?;
    draw_areas(root, lay, &site.scenario)?;
    draw_walls(root, lay, &site.scenario)?;
    draw_obstacles(root, lay, &site.scenario)?;
    draw_movers(root, lay, site, trace)?;
    if let Some(schedule) = &trace.schedule {
        draw_wall_of_bricks(root, lay, site, schedule)?;
        draw_goals(root, lay, schedule)?;
    }
    draw_robots(root, lay, site, trace)?;
    draw_events(root, lay, trace)?;
    draw_labels(root, lay, site, trace)?;
    draw_legend(root, lay)?;
    draw_title(root, site, trace, metrics, title)
}

// ---------------------------------------------------------------------------------------------
// Text

fn font(size: f64, color: RGBColor, h: HPos, v: VPos) -> TextStyle<'static> {
    ("sans-serif", size).into_font().color(&color).pos(Pos::new(h, v))
}

fn bold(size: f64, color: RGBColor, h: HPos, v: VPos) -> TextStyle<'static> {
    FontDesc::new(FontFamily::SansSerif, size, FontStyle::Bold).color(&color).pos(Pos::new(h, v))
}

fn text(area: &Area<'_>, s: &str, at: Px, style: TextStyle<'static>) -> Drawn {
    area.draw(&Text::new(s.to_string(), at, style))
}

// ---------------------------------------------------------------------------------------------
// Site layers

/// Light lines every metre and tick labels along the bottom and left walls.
fn draw_grid(area: &Area<'_>, lay: &Layout, sc: &Scenario) -> Drawn {
    let (w, h) = (sc.site.width, sc.site.height);
    let wall = WALL_THICKNESS;
    let step = if w.max(h) > 16.0 { 2 } else { 1 };
    let style = GRID.stroke_width(1);
    for i in (0..=w.floor() as i32).step_by(step) {
        let x = i as f32;
        area.draw(&PathElement::new(vec![lay.px(x, 0.0), lay.px(x, h)], style))?;
        let (px, py) = lay.px(x, -wall);
        text(area, &format!("{i}"), (px, py + 6), font(13.0, MUTED, HPos::Center, VPos::Top))?;
    }
    for j in (0..=h.floor() as i32).step_by(step) {
        let y = j as f32;
        area.draw(&PathElement::new(vec![lay.px(0.0, y), lay.px(w, y)], style))?;
        let (px, py) = lay.px(-wall, y);
        text(area, &format!("{j}"), (px - 6, py), font(13.0, MUTED, HPos::Right, VPos::Center))?;
    }
    let (px, py) = lay.px(w + wall, -wall);
    text(area, "m", (px, py + 6), font(13.0, MUTED, HPos::Right, VPos::Top))
}

/// The material, execution and monitor areas with their colours and names.
fn site_areas(sc: &Scenario) -> [(Rect, RGBColor, &'static str); 3] {
    let s = &sc.site;
    [
        (s.material_area, MATERIAL, "material area"),
        (s.execution_area, EXECUTION, "execution area"),
        (s.monitor_area, MONITOR, "monitor area"),
    ]
}

/// The three areas as translucent rectangles.
fn draw_areas(area: &Area<'_>, lay: &Layout, sc: &Scenario) -> Drawn {
    for (rect, color, _) in site_areas(sc) {
        let corners = [lay.px(rect[0], rect[3]), lay.px(rect[2], rect[1])];
        area.draw(&Rectangle::new(corners, color.mix(0.16).filled()))?;
        area.draw(&Rectangle::new(corners, color.mix(0.7).stroke_width(1)))?;
    }
    Ok(())
}

/// The four site walls, as thick as the physics makes them.
fn draw_walls(area: &Area<'_>, lay: &Layout, sc: &Scenario) -> Drawn {
    let (w, h, t) = (sc.site.width, sc.site.height, WALL_THICKNESS);
    for [x0, y0, x1, y1] in [[-t, -t, w + t, 0.0], [-t, h, w + t, h + t], [-t, 0.0, 0.0, h], [w, 0.0, w + t, h]] {
        area.draw(&Rectangle::new([lay.px(x0, y1), lay.px(x1, y0)], WALL.filled()))?;
    }
    Ok(())
}

/// Static boxes and discs in grey.
fn draw_obstacles(area: &Area<'_>, lay: &Layout, sc: &Scenario) -> Drawn {
    for o in &sc.site.obstacles {
        let [cx, cy] = o.center;
        match (o.size, o.radius) {
            (Some([sw, sh]), _) => {
                let rect = [lay.px(cx - 0.5 * sw, cy + 0.5 * sh), lay.px(cx + 0.5 * sw, cy - 0.5 * sh)];
                area.draw(&Rectangle::new(rect, OBSTACLE.filled()))?;
                area.draw(&Rectangle::new(rect, WALL.stroke_width(1)))?;
            }
            (None, Some(r)) => {
                area.draw(&Circle::new(lay.px(cx, cy), lay.len(r), OBSTACLE.filled()))?;
                area.draw(&Circle::new(lay.px(cx, cy), lay.len(r), WALL.stroke_width(1)))?;
            }
            (None, None) => {}
        }
    }
    Ok(())
}

/// Each moving obstacle: its loop (dashed), the path it drove this episode, its final pose.
fn draw_movers(area: &Area<'_>, lay: &Layout, site: &Site, trace: &Trace) -> Drawn {
    for (m, mo) in site.scenario.site.moving_obstacles.iter().enumerate() {
        let mut waypoints: Vec<Px> = mo.waypoints.iter().map(|w| lay.px(w[0], w[1])).collect();
        waypoints.extend(waypoints.first().copied());
        area.draw(&DashedPathElement::new(waypoints, 6, 4, MOVER.mix(0.8).stroke_width(1)))?;
        let path = lay.polyline(trace.movers.iter().filter_map(|p| p.get(m)).map(|&(x, y, _)| (x, y)));
        area.draw(&PathElement::new(path, MOVER.mix(0.45).stroke_width(4)))?;
        let Some(&(x, y, heading)) = trace.movers.last().and_then(|p| p.get(m)) else { continue };
        match (mo.size, mo.radius) {
            (Some([sw, sh]), _) => {
                let (c, s) = (heading.cos(), heading.sin());
                let corners: Vec<Px> = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
                    .iter()
                    .map(|&(u, v)| {
                        let (dx, dy) = (0.5 * sw * u, 0.5 * sh * v);
                        lay.px(x + c * dx - s * dy, y + s * dx + c * dy)
                    })
                    .collect();
                area.draw(&Polygon::new(corners.clone(), MOVER.mix(0.6).filled()))?;
                area.draw(&closed(corners, WALL.stroke_width(1)))?;
            }
            (_, r) => {
                let r = lay.len(r.unwrap_or(site.scenario.robot.radius));
                area.draw(&Circle::new(lay.px(x, y), r, MOVER.mix(0.6).filled()))?;
                area.draw(&Circle::new(lay.px(x, y), r, WALL.stroke_width(1)))?;
            }
        }
    }
    Ok(())
}

/// The wall of this episode: every brick of every course along the wall line.
fn draw_wall_of_bricks(area: &Area<'_>, lay: &Layout, site: &Site, schedule: &Schedule) -> Drawn {
    let topo = &site.topology;
    let half_len = 0.5 * site.scenario.schedule.brick_length;
    let half_thick = 0.08;
    let o = schedule.wall_origin;
    // Upper courses first, so the bottom course's joints show on top.
    let mut bricks: Vec<usize> = (0..topo.offset.len()).collect();
    bricks.sort_by_key(|&b| std::cmp::Reverse(topo.course[b]));
    for b in bricks {
        let x = o.x + topo.offset[b];
        let rect = [lay.px(x - half_len, o.y + half_thick), lay.px(x + half_len, o.y - half_thick)];
        area.draw(&Rectangle::new(rect, BRICK.filled()))?;
        area.draw(&Rectangle::new(rect, RGBColor(90, 25, 20).stroke_width(1)))?;
    }
    Ok(())
}

/// The goal points of this episode's tasks: pickups and staging points of deliveries, the
/// bricklayers' work points, the inspectors' viewpoints.
fn draw_goals(area: &Area<'_>, lay: &Layout, schedule: &Schedule) -> Drawn {
    for task in &schedule.tasks {
        let legs = &task.legs[..task.n_legs as usize];
        for (leg, p) in legs.iter().enumerate() {
            let goal = match (task.kind, leg) {
                (TaskKind::Deliver, 0) => Goal::Pickup,
                (TaskKind::Deliver, _) => Goal::Staging,
                (TaskKind::Lay, _) => Goal::WorkPoint,
                (TaskKind::Inspect, _) => Goal::Viewpoint,
            };
            goal.mark().draw(area, lay.px(p.x, p.y))?;
        }
    }
    Ok(())
}

/// Every robot's path in its role's colour, its start (hollow, robot-sized) and its end pose
/// (filled, with a heading tick).
fn draw_robots(area: &Area<'_>, lay: &Layout, site: &Site, trace: &Trace) -> Drawn {
    let r = lay.len(site.scenario.robot.radius);
    for i in 0..site.scenario.robots.len() {
        let role = trace.roles.get(i).copied().unwrap_or(site.scenario.robots[i].role);
        let color = role_color(role);
        let path = lay.polyline(trace.poses.iter().filter_map(|p| p.get(i)).map(|&(x, y, _)| (x, y)));
        area.draw(&PathElement::new(path, color.mix(0.85).stroke_width(2)))?;
        if let Some(&(x, y, _)) = trace.poses.first().and_then(|p| p.get(i)) {
            let at = lay.px(x, y);
            area.draw(&Circle::new(at, r, color.stroke_width(2)))?;
        }
        if let Some(&(x, y, heading)) = trace.poses.last().and_then(|p| p.get(i)) {
            let at = lay.px(x, y);
            area.draw(&Circle::new(at, r, color.mix(0.6).filled()))?;
            area.draw(&Circle::new(at, r, INK.stroke_width(1)))?;
            let tip = lay.px(
                x + 1.5 * site.scenario.robot.radius * heading.cos(),
                y + 1.5 * site.scenario.robot.radius * heading.sin(),
            );
            area.draw(&PathElement::new(vec![at, tip], INK.stroke_width(2)))?;
        }
    }
    Ok(())
}

/// Task events where they happened; collisions as red crosses.
fn draw_events(area: &Area<'_>, lay: &Layout, trace: &Trace) -> Drawn {
    // Collisions last, so nothing hides them.
    let (collisions, others): (Vec<&TraceEvent>, Vec<&TraceEvent>) =
        trace.events.iter().partition(|e| matches!(e.kind, TraceKind::Collision(_)));
    for e in others.into_iter().chain(collisions) {
        Event::of(e.kind).mark().draw(area, lay.px(e.pos.0, e.pos.1))?;
    }
    Ok(())
}

/// Names on top of everything else in the site, each on a pale backing so paths do not hide
/// it: the areas (top-left inside), obstacles and moving obstacles (above them), and the robots'
/// indices (above their start and end poses).
fn draw_labels(area: &Area<'_>, lay: &Layout, site: &Site, trace: &Trace) -> Drawn {
    let sc = &site.scenario;
    for (rect, color, name) in site_areas(sc) {
        let (x, y) = lay.px(rect[0], rect[3]);
        backed(area, name, (x + 5, y + 4), bold(14.0, color, HPos::Left, VPos::Top))?;
    }
    let above = |x: f32, top: f32| {
        let (px, py) = lay.px(x, top);
        (px, py - 3)
    };
    for o in sc.site.obstacles.iter().filter(|o| !o.label.is_empty()) {
        let top = o.center[1] + o.size.map_or(o.radius.unwrap_or(0.0), |s| 0.5 * s[1]);
        backed(area, &o.label, above(o.center[0], top), font(13.0, INK, HPos::Center, VPos::Bottom))?;
    }
    for (m, mo) in sc.site.moving_obstacles.iter().enumerate().filter(|(_, mo)| !mo.label.is_empty()) {
        let Some(&(x, y, _)) = trace.movers.last().and_then(|p| p.get(m)) else { continue };
        let reach = mo.size.map_or(mo.radius.unwrap_or(sc.robot.radius), |s| 0.5 * s[0].hypot(s[1]));
        backed(area, &mo.label, above(x, y + reach), font(13.0, INK, HPos::Center, VPos::Bottom))?;
    }
    for i in 0..sc.robots.len() {
        let role = trace.roles.get(i).copied().unwrap_or(sc.robots[i].role);
        let name = format!("R{i}");
        let start = trace.poses.first().and_then(|p| p.get(i));
        let end = trace.poses.last().and_then(|p| p.get(i));
        // One label where the robot ended close to where it started.
        let end = end.filter(|e| start.is_none_or(|s| (e.0 - s.0).hypot(e.1 - s.1) > 2.5 * sc.robot.radius));
        for &(x, y, _) in start.into_iter().chain(end) {
            backed(
                area,
                &name,
                above(x, y + sc.robot.radius),
                bold(13.0, role_color(role), HPos::Center, VPos::Bottom),
            )?;
        }
    }
    Ok(())
}

/// Text on a translucent white box of its (estimated) size.
fn backed(area: &Area<'_>, s: &str, at: Px, style: TextStyle<'static>) -> Drawn {
    let (w, h) = area.estimate_text_size(s, &style)?;
    let (w, h) = (w as i32, h as i32);
    let x0 = match style.pos.h_pos {
        HPos::Left => at.0,
        HPos::Center => at.0 - w / 2,
        HPos::Right => at.0 - w,
    };
    let y0 = match style.pos.v_pos {
        VPos::Top => at.1,
        VPos::Center => at.1 - h / 2,
        VPos::Bottom => at.1 - h,
    };
    area.draw(&Rectangle::new([(x0 - 2, y0 - 1), (x0 + w + 2, y0 + h + 1)], WHITE.mix(0.7).filled()))?;
    text(area, s, at, style)
}

// ---------------------------------------------------------------------------------------------
// Markers

/// Shapes of point markers.
#[derive(Clone, Copy)]
enum Shape {
    Square,
    Diamond,
    Triangle,
    TriangleDown,
    Star,
    Ring,
    Plus,
    Cross,
}

/// A point marker: a shape of a size (half-width, pixels), filled and/or outlined.
#[derive(Clone, Copy)]
struct Mark {
    shape: Shape,
    size: i32,
    fill: Option<RGBColor>,
    stroke: RGBColor,
    width: u32,
}

impl Mark {
    fn draw(&self, area: &Area<'_>, (x, y): Px) -> Drawn {
        let s = self.size;
        let stroke = self.stroke.stroke_width(self.width);
        let outline: Vec<Px> = match self.shape {
            Shape::Ring => return area.draw(&Circle::new((x, y), s, stroke)),
            Shape::Plus => {
                area.draw(&PathElement::new(vec![(x - s, y), (x + s, y)], stroke))?;
                return area.draw(&PathElement::new(vec![(x, y - s), (x, y + s)], stroke));
            }
            Shape::Cross => {
                area.draw(&PathElement::new(vec![(x - s, y - s), (x + s, y + s)], stroke))?;
                return area.draw(&PathElement::new(vec![(x - s, y + s), (x + s, y - s)], stroke));
            }
            Shape::Square => vec![(x - s, y - s), (x + s, y - s), (x + s, y + s), (x - s, y + s)],
            Shape::Diamond => vec![(x, y - s - 1), (x + s + 1, y), (x, y + s + 1), (x - s - 1, y)],
            Shape::Triangle => vec![(x, y - s - 1), (x + s + 1, y + s), (x - s - 1, y + s)],
            Shape::TriangleDown => vec![(x, y + s + 1), (x + s + 1, y - s), (x - s - 1, y - s)],
            Shape::Star => (0..10)
                .map(|k| {
                    let a = std::f32::consts::PI * (k as f32 / 5.0 - 0.5);
                    let r = if k % 2 == 0 { s as f32 + 1.5 } else { 0.45 * s as f32 };
                    (x + (r * a.cos()).round() as i32, y + (r * a.sin()).round() as i32)
                })
                .collect(),
        };
        if let Some(fill) = self.fill {
            area.draw(&Polygon::new(outline.clone(), fill.filled()))?;
        }
        area.draw(&closed(outline, stroke))
    }
}

/// A closed outline through `pts`.
fn closed(mut pts: Vec<Px>, style: ShapeStyle) -> PathElement<Px> {
    pts.extend(pts.first().copied());
    PathElement::new(pts, style)
}

/// Kinds of goal points.
#[derive(Clone, Copy)]
enum Goal {
    Pickup,
    Staging,
    WorkPoint,
    Viewpoint,
}

impl Goal {
    const ALL: [Goal; 4] = [Goal::Pickup, Goal::Staging, Goal::WorkPoint, Goal::Viewpoint];

    fn mark(self) -> Mark {
        let (shape, role) = match self {
            Goal::Pickup => (Shape::Square, Role::Deliveryman),
            Goal::Staging => (Shape::Diamond, Role::Deliveryman),
            Goal::WorkPoint => (Shape::Triangle, Role::Bricklayer),
            Goal::Viewpoint => (Shape::TriangleDown, Role::Inspector),
        };
        Mark { shape, size: 4, fill: Some(role_color(role)), stroke: WHITE, width: 1 }
    }

    fn name(self) -> &'static str {
        match self {
            Goal::Pickup => "pickup (deliver, leg 0)",
            Goal::Staging => "staging point (deliver, leg 1)",
            Goal::WorkPoint => "lay work point",
            Goal::Viewpoint => "inspection viewpoint",
        }
    }
}

/// Kinds of task events, as drawn.
#[derive(Clone, Copy)]
enum Event {
    Assigned,
    Arrived,
    Done,
    Collision,
    Violation,
}

impl Event {
    const ALL: [Event; 5] = [Event::Assigned, Event::Arrived, Event::Done, Event::Collision, Event::Violation];

    fn of(kind: TraceKind) -> Self {
        match kind {
            TraceKind::Assigned(_) => Event::Assigned,
            TraceKind::Arrived(..) => Event::Arrived,
            TraceKind::Done(_) => Event::Done,
            TraceKind::Collision(_) => Event::Collision,
            TraceKind::Violation => Event::Violation,
        }
    }

    fn mark(self) -> Mark {
        let (shape, size, fill, stroke, width) = match self {
            Event::Assigned => (Shape::Plus, 5, None, INK, 2),
            Event::Arrived => (Shape::Ring, 8, None, INK, 1),
            Event::Done => (Shape::Star, 6, Some(GOLD), INK, 1),
            Event::Collision => (Shape::Cross, 6, None, COLLISION, 3),
            Event::Violation => (Shape::Diamond, 5, None, VIOLATION, 2),
        };
        Mark { shape, size, fill, stroke, width }
    }

    fn name(self) -> &'static str {
        match self {
            Event::Assigned => "task assigned",
            Event::Arrived => "arrived at a goal",
            Event::Done => "task done",
            Event::Collision => "collision",
            Event::Violation => "logic violation",
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Legend and title

/// What a legend row shows left of its text.
enum Key {
    /// A path in a colour, with a dot.
    Role(Role),
    /// A hollow robot-sized circle.
    Start,
    /// A filled circle with a heading tick.
    End,
    Mark(Mark),
    /// A filled box with an outline.
    Patch(RGBColor, f64),
    /// A dashed line.
    Dashed(RGBColor),
    /// A thick translucent line.
    Band(RGBColor),
}

/// Legend rows: a heading (no key) or a key and its text.
fn legend_entries() -> Vec<(Option<Key>, &'static str)> {
    let mut rows: Vec<(Option<Key>, &'static str)> = vec![(None, "Robots")];
    rows.extend(Role::ALL.map(|r| (Some(Key::Role(r)), r.name())));
    rows.push((Some(Key::Start), "start pose"));
    rows.push((Some(Key::End), "end pose and heading"));
    rows.push((None, "Goals"));
    rows.extend(Goal::ALL.map(|g| (Some(Key::Mark(g.mark())), g.name())));
    rows.push((Some(Key::Patch(BRICK, 1.0)), "wall being built"));
    rows.push((None, "Events"));
    rows.extend(Event::ALL.map(|e| (Some(Key::Mark(e.mark())), e.name())));
    rows.push((None, "Obstacles"));
    rows.push((Some(Key::Patch(OBSTACLE, 1.0)), "static obstacle"));
    rows.push((Some(Key::Dashed(MOVER)), "moving obstacle loop"));
    rows.push((Some(Key::Band(MOVER)), "moving obstacle path"));
    rows
}

fn legend_rows() -> i32 {
    legend_entries().len() as i32
}

fn draw_legend(area: &Area<'_>, lay: &Layout) -> Drawn {
    let x = lay.legend_x;
    let mut y = TITLE_H + 6;
    for (key, label) in legend_entries() {
        let Some(key) = key else {
            text(area, label, (x, y + ROW_H / 2), bold(15.0, INK, HPos::Left, VPos::Center))?;
            y += ROW_H;
            continue;
        };
        let c = (x + 14, y + ROW_H / 2);
        match key {
            Key::Role(role) => {
                let color = role_color(role);
                area.draw(&PathElement::new(vec![(c.0 - 12, c.1), (c.0 + 12, c.1)], color.stroke_width(2)))?;
                area.draw(&Circle::new(c, 4, color.filled()))?;
            }
            Key::Start => area.draw(&Circle::new(c, 7, INK.stroke_width(2)))?,
            Key::End => {
                area.draw(&Circle::new(c, 7, MUTED.filled()))?;
                area.draw(&Circle::new(c, 7, INK.stroke_width(1)))?;
                area.draw(&PathElement::new(vec![c, (c.0 + 11, c.1)], INK.stroke_width(2)))?;
            }
            Key::Mark(mark) => mark.draw(area, c)?,
            Key::Patch(color, alpha) => {
                let rect = [(c.0 - 10, c.1 - 5), (c.0 + 10, c.1 + 5)];
                area.draw(&Rectangle::new(rect, color.mix(alpha).filled()))?;
                area.draw(&Rectangle::new(rect, WALL.stroke_width(1)))?;
            }
            Key::Dashed(color) => {
                let line = vec![(c.0 - 12, c.1), (c.0 + 12, c.1)];
                area.draw(&DashedPathElement::new(line, 6, 4, color.stroke_width(1)))?;
            }
            Key::Band(color) => {
                area.draw(&PathElement::new(vec![(c.0 - 12, c.1), (c.0 + 12, c.1)], color.mix(0.45).stroke_width(4)))?;
            }
        }
        text(area, label, (x + 32, y + ROW_H / 2), font(14.0, INK, HPos::Left, VPos::Center))?;
        y += ROW_H;
    }
    Ok(())
}

/// The title line (`title`, then the episode's result) and a line of further metrics.
fn draw_title(area: &Area<'_>, site: &Site, trace: &Trace, m: &EpisodeMetrics, title: &str) -> Drawn {
    let result_color = if m.success() { RGBColor(20, 120, 40) } else { COLLISION };
    let head = format!("{title} — {}", outcome(m));
    text(area, &head, (LEFT, 20), bold(20.0, INK, HPos::Left, VPos::Center))?;
    let flag = if m.success() { "●" } else { "✕" };
    text(area, flag, (LEFT - 22, 20), bold(20.0, result_color, HPos::Left, VPos::Center))?;
    let robots = trace.roles.len().max(site.scenario.robots.len());
    let sub = format!(
        "{} robots · tasks done {}/{} · {:.1} s simulated · {:.1} m driven · idle {:.0} % · {} logic violations",
        robots,
        m.tasks_done,
        m.tasks_total,
        m.duration_s,
        m.distance_m,
        100.0 * m.idle_fraction,
        m.logic_violations(),
    );
    text(area, &sub, (LEFT, 44), font(14.0, MUTED, HPos::Left, VPos::Center))
}

// ---------------------------------------------------------------------------------------------
// Animation

/// SMIL elements that drive a robot marker (role colour, heading tick) along each robot's poses
/// and each moving obstacle along its own, one frame per control step, `speed` simulated seconds
/// per second, looped; and a progress bar under the title.
fn animation(lay: &Layout, site: &Site, trace: &Trace, speed: f32) -> String {
    let sc = &site.scenario;
    let frames = trace.poses.len().max(2);
    let dur = ((frames - 1) as f32 * sc.dt / speed).max(0.1);
    let mut out = String::from("\n<g id=\"animation\">\n");
    // `values` of a translate (pixels) and a rotate (degrees, y down, unwrapped so that no turn
    // goes the long way round).
    let motion = |poses: &mut dyn Iterator<Item = (f32, f32, f32)>| {
        let (mut moves, mut turns) = (String::new(), String::new());
        let mut last: Option<f32> = None;
        for (x, y, heading) in poses {
            let (px, py) = lay.px(x, y);
            let mut deg = -heading.to_degrees();
            if let Some(prev) = last {
                deg = prev + (deg - prev + 180.0).rem_euclid(360.0) - 180.0;
            }
            last = Some(deg);
            let _ = write!(moves, "{px},{py};");
            let _ = write!(turns, "{deg:.1};");
        }
        moves.pop();
        turns.pop();
        // Where a viewer without SMIL shows the marker: the last pose (where the picture ends).
        let base =
            format!("translate({}) rotate({:.1})", moves.rsplit(';').next().unwrap_or("0,0"), last.unwrap_or(0.0));
        let anim = |kind: &str, values: &str, additive: &str| {
            format!(
                "<animateTransform attributeName=\"transform\" type=\"{kind}\" dur=\"{dur:.3}s\" \
                 repeatCount=\"indefinite\" calcMode=\"linear\" values=\"{values}\"{additive}/>"
            )
        };
        let anims = format!("{}{}", anim("translate", &moves, ""), anim("rotate", &turns, " additive=\"sum\""));
        (base, anims)
    };
    for (m, mo) in sc.site.moving_obstacles.iter().enumerate() {
        let mut poses = trace.movers.iter().filter_map(|p| p.get(m).copied());
        let shape = match (mo.size, mo.radius) {
            (Some([w, h]), _) => {
                let (w, h) = (lay.len(w), lay.len(h));
                format!("<rect x=\"{}\" y=\"{}\" width=\"{w}\" height=\"{h}\"", -w / 2, -h / 2)
            }
            (_, r) => format!("<circle r=\"{}\"", lay.len(r.unwrap_or(sc.robot.radius))),
        };
        let (base, anims) = motion(&mut poses);
        let _ = writeln!(
            out,
            "<g transform=\"{base}\">{anims}{shape} fill=\"#787878\" fill-opacity=\"0.85\" stroke=\"#464646\"/></g>"
        );
    }
    let r = lay.len(sc.robot.radius);
    let tip = lay.len(1.5 * sc.robot.radius);
    for i in 0..sc.robots.len() {
        let role = trace.roles.get(i).copied().unwrap_or(sc.robots[i].role);
        let RGBColor(cr, cg, cb) = role_color(role);
        let mut poses = trace.poses.iter().filter_map(|p| p.get(i).copied());
        let (base, anims) = motion(&mut poses);
        let _ = writeln!(
            out,
            "<g transform=\"{base}\">{anims}<circle r=\"{r}\" fill=\"rgb({cr},{cg},{cb})\" fill-opacity=\"0.85\" stroke=\"#282828\" \
             stroke-width=\"2\"/><line x1=\"0\" y1=\"0\" x2=\"{tip}\" y2=\"0\" stroke=\"#282828\" \
             stroke-width=\"3\"/></g>"
        );
    }
    let (x0, x1) = (LEFT, lay.legend_x - 24);
    let _ = writeln!(
        out,
        "<rect x=\"{x0}\" y=\"54\" width=\"{}\" height=\"3\" fill=\"#e4e4e4\"/>\
         <rect x=\"{x0}\" y=\"54\" width=\"0\" height=\"3\" fill=\"#6e6e6e\">\
         <animate attributeName=\"width\" dur=\"{dur:.3}s\" repeatCount=\"indefinite\" values=\"0;{}\"/></rect>",
        x1 - x0,
        x1 - x0
    );
    out.push_str("</g>\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(scenario: &str, policy_name: &str, seed: u64) -> (VecEnv, EpisodeMetrics) {
        let mut env = VecEnv::new(Scenario::embedded(scenario).unwrap(), 1, seed).unwrap();
        env.enable_trace();
        let mut p = policy::baseline(policy_name, seed).unwrap();
        let m = policy::run_env(&mut env, p.as_mut());
        (env, m)
    }

    #[test]
    fn render_svg_draws_every_layer() {
        let dir = std::env::temp_dir().join(format!("sitecrew-render-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for (scenario, policy_name) in [("default", "oracle"), ("site-large", "greedy")] {
            let (env, m) = episode(scenario, policy_name, 0);
            let trace = env.trace().unwrap();
            assert!(trace.complete);
            let path = dir.join(format!("{scenario}.svg"));
            render_svg(env.site(), trace, &m, &format!("{scenario} test"), None, &path).unwrap();
            let svg = std::fs::read_to_string(&path).unwrap();
            assert!(svg.starts_with("<svg"), "{scenario}: not an SVG");
            for needle in ["material area", "execution area", "monitor area", "bricklayer", "collision", "R0"] {
                assert!(svg.contains(needle), "{scenario}: no `{needle}` in the picture");
            }
            assert!(svg.contains(&format!("{scenario} test — {}", outcome(&m))));
            assert!(svg.contains("<polyline"), "{scenario}: no paths");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn render_svg_names_the_path_it_cannot_write() {
        let (env, m) = episode("default", "oracle", 1);
        let path = std::env::temp_dir().join("sitecrew-no-such-dir-for-render").join("x.svg");
        let err = render_svg(env.site(), env.trace().unwrap(), &m, "t", None, &path).unwrap_err();
        assert!(format!("{err:#}").contains(&path.display().to_string()), "{err:#}");
    }
}
