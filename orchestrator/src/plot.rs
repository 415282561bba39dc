//! `sitecrew plot`: pictures of a training run from its run directory.
//!
//! * `training.svg`: against the update number, the last 100 episodes' mean return and success
//!   rate, the PPO policy and value losses, entropy, approximate KL, explained variance and the
//!   learner's samples/s — from `metrics.jsonl`.
//! * `fig3-logic-idle.svg`: the paper's Fig. 3 — each robot's cumulative r_logic and r_idle of
//!   every finished episode (its episode return of that term) against the episode count, raw and
//!   as a moving mean — from `episodes.jsonl`.
//!
//! Both files are JSON lines appended by the learner. A last line without its newline is a line
//! still being written (or cut by a kill) and is skipped; any other line that is not what the
//! learner writes is refused with the file and line named, and nothing is drawn.

use std::ops::Range;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow, bail};
use clap::{Args, ValueEnum};
use plotters::coord::Shift;
use plotters::prelude::*;
use serde_json::Value;
use sitecrew_learner::metrics::{EpisodeLine, MetricsLine, UpdateLine};

/// Arguments of `sitecrew plot`.
#[derive(Args)]
pub struct PlotArgs {
    /// Run directory of `sitecrew train` (holds metrics.jsonl and episodes.jsonl).
    #[arg(long)]
    run: PathBuf,
    /// Picture format (only SVG is built in: see png).
    #[arg(long, value_enum, default_value_t = Format::Svg)]
    format: Format,
    /// Output directory (default: RUN/plots).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Reward terms Fig. 3 draws, one panel each (any of the reward's term names).
    #[arg(long, value_delimiter = ',', default_value = "logic,idle")]
    fig3_terms: Vec<String>,
}

/// Picture formats of `sitecrew plot`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Format {
    /// Scalable vector graphics (any browser; GitHub shows them in READMEs).
    Svg,
    /// Not built in: plotters draws text into bitmaps only through font-kit (system fontconfig
    /// and FreeType) or a font file shipped with the program. Convert the SVGs instead.
    Png,
}

/// Names of the files `sitecrew plot` writes.
pub const TRAINING_FILE: &str = "training.svg";
/// See [`TRAINING_FILE`].
pub const FIG3_FILE: &str = "fig3-logic-idle.svg";

/// Runs `sitecrew plot`.
pub fn run(args: PlotArgs) -> Result<()> {
    if args.format == Format::Png {
        bail!(
            "--format png is not built in: plotters' bitmap backend draws text only through font-kit, which \
             links the system's fontconfig and FreeType, or a font file shipped with the program; use \
             --format svg (the default) and convert, e.g. `rsvg-convert -o training.png training.svg`"
        );
    }
    let run = &args.run;
    if !run.is_dir() {
        bail!("{} is not a directory (give the run directory of `sitecrew train` with --run)", run.display());
    }
    for t in &args.fig3_terms {
        if !sitecrew_env::TERM_NAMES.contains(&t.as_str()) {
            bail!("--fig3-terms: no reward term `{t}` (the terms: {})", sitecrew_env::TERM_NAMES.join(", "));
        }
    }
    if args.fig3_terms.is_empty() {
        bail!("--fig3-terms: name at least one reward term");
    }
    let title = run_title(run)?;
    let (panels, updates) = read_metrics(&run.join("metrics.jsonl"))?;
    let episodes = read_episodes(&run.join("episodes.jsonl"), &args.fig3_terms)?;
    let out = args.out.clone().unwrap_or_else(|| run.join("plots"));
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let path = out.join(TRAINING_FILE);
    draw_training(&panels, &title, &path)?;
    println!("wrote {} ({updates} updates)", path.display());
    if episodes.is_empty() {
        eprintln!("no finished episode in {} yet: {FIG3_FILE} not drawn", run.join("episodes.jsonl").display());
    } else {
        let path = out.join(FIG3_FILE);
        draw_fig3(&episodes, &args.fig3_terms, &title, &path)?;
        println!("wrote {} ({} episodes)", path.display(), episodes.first().map_or(0, |r| r.terms[0].len()));
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Reading

/// `<run dir name> · <scenario>` from the run's `run.json` (just the name without one).
fn run_title(run: &Path) -> Result<String> {
    let name = run.file_name().map_or_else(|| run.display().to_string(), |n| n.to_string_lossy().into_owned());
    let path = run.join("run.json");
    if !path.exists() {
        return Ok(name);
    }
    let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let v: Value = serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))?;
    Ok(match v.get("scenario").and_then(Value::as_str) {
        Some(s) => format!("{name} · {s}"),
        None => name,
    })
}

/// The lines of a JSON-lines file as `T`, with their line numbers (from 1); `what` names the
/// expected line in the error for one that is not. A last line without its newline (the learner
/// is writing it) is skipped.
fn read_jsonl<T: serde::de::DeserializeOwned>(path: &Path, what: &str) -> Result<Vec<(usize, T)>> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            bail!("{}: not found (is this the run directory of `sitecrew train`?)", path.display())
        }
        Err(e) => return Err(anyhow!("cannot read {}: {e}", path.display())),
    };
    let complete = if text.ends_with('\n') { text.len() } else { text.rfind('\n').map_or(0, |i| i + 1) };
    if complete < text.len() {
        let n = text[..complete].lines().count() + 1;
        tracing::warn!(file = %path.display(), line = n, "skipping an unfinished last line");
    }
    let mut out = Vec::new();
    for (i, line) in text[..complete].lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v: T = serde_json::from_str(line).map_err(|e| anyhow!("{}:{}: not {what}: {e}", path.display(), i + 1))?;
        out.push((i + 1, v));
    }
    Ok(out)
}

/// One training curve: a name and its points (x, y).
struct Series {
    name: &'static str,
    points: Vec<(f64, f64)>,
}

/// A panel of training curves.
struct Panel {
    title: &'static str,
    series: Vec<Series>,
}

/// One training curve's source: its name, whether it describes the last 100 episodes (no data
/// until one has finished), and its value in an update line.
type Source = (&'static str, bool, fn(&UpdateLine) -> f64);

/// What the training curves show: panel title, then each series' source.
const PANELS: [(&str, &[Source]); 8] = [
    ("mean return (last 100 episodes)", &[("mean return", true, |m| m.episodes.mean_return)]),
    (
        "success (last 100 episodes)",
        &[
            ("success rate", true, |m| m.episodes.success_rate),
            ("r_logic at maximum", true, |m| m.episodes.logic_max_rate),
        ],
    ),
    ("policy loss", &[("policy loss", false, |m| m.stats.policy_loss as f64)]),
    ("value loss", &[("value loss", false, |m| m.stats.value_loss as f64)]),
    ("entropy", &[("entropy", false, |m| m.stats.entropy as f64)]),
    ("approx KL", &[("approx KL", false, |m| m.stats.approx_kl as f64)]),
    ("explained variance", &[("explained variance", false, |m| m.stats.explained_variance as f64)]),
    ("learner samples/s", &[("samples/s", false, |m| m.samples_per_s)]),
];

/// The update lines of `metrics.jsonl` as training panels (the final line is skipped), and how
/// many there were.
fn read_metrics(path: &Path) -> Result<(Vec<Panel>, usize)> {
    let lines = read_jsonl::<MetricsLine>(path, "a metrics line of the learner")?;
    let mut panels: Vec<Panel> = PANELS
        .iter()
        .map(|(title, series)| Panel {
            title,
            series: series.iter().map(|(name, _, _)| Series { name, points: Vec::new() }).collect(),
        })
        .collect();
    let mut updates = 0;
    for (_, line) in &lines {
        let MetricsLine::Update(m) = line else { continue };
        updates += 1;
        let have_episodes = m.episodes.window > 0;
        for (panel, (_, sources)) in panels.iter_mut().zip(PANELS) {
            for (series, (_, of_episodes, get)) in panel.series.iter_mut().zip(sources.iter()) {
                if *of_episodes && !have_episodes {
                    continue;
                }
                let y = get(m);
                if y.is_finite() {
                    series.points.push((m.update as f64, y));
                }
            }
        }
    }
    if updates == 0 {
        bail!("{}: no update line yet (the run has not finished its first PPO update)", path.display());
    }
    Ok((panels, updates))
}

/// One robot's returns of some reward terms, per episode in arrival order.
struct RobotCurves {
    label: String,
    /// One curve per term asked for.
    terms: Vec<Points>,
}

/// The robots' returns of `terms` (r_logic and r_idle for the paper's Fig. 3) from
/// `episodes.jsonl`.
fn read_episodes(path: &Path, terms: &[String]) -> Result<Vec<RobotCurves>> {
    let lines = read_jsonl::<EpisodeLine>(path, "an episode line of the learner")?;
    let mut robots: Vec<RobotCurves> = Vec::new();
    for (k, (n, e)) in lines.iter().enumerate() {
        for (i, r) in e.robots.iter().enumerate() {
            let get = |term: &String| -> Result<f64> {
                r.returns
                    .get(term)
                    .map(|&v| v as f64)
                    .ok_or_else(|| anyhow!("{}:{n}: no return `robots.{i}.returns.{term}`", path.display()))
            };
            let values = terms.iter().map(get).collect::<Result<Vec<f64>>>()?;
            if robots.len() <= i {
                let label = match &r.role {
                    Some(role) => format!("R{i} {role}"),
                    None => format!("R{i}"),
                };
                robots.push(RobotCurves { label, terms: vec![Vec::new(); terms.len()] });
            }
            let x = (k + 1) as f64;
            for (curve, v) in robots[i].terms.iter_mut().zip(values) {
                curve.push((x, v));
            }
        }
    }
    Ok(robots)
}

// ---------------------------------------------------------------------------------------------
// Drawing

type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;

const INK: RGBColor = RGBColor(40, 40, 40);
/// Line colours, one per series or robot (the first three are the roles' colours in `render`).
const COLORS: [RGBColor; 8] = [
    RGBColor(150, 75, 25),
    RGBColor(128, 50, 160),
    RGBColor(0, 135, 135),
    RGBColor(50, 110, 220),
    RGBColor(225, 120, 0),
    RGBColor(40, 160, 70),
    RGBColor(200, 30, 60),
    RGBColor(110, 110, 110),
];

/// The range of `values` with a margin (and some width when they are all equal).
fn padded(values: impl Iterator<Item = f64>) -> Range<f64> {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if !lo.is_finite() {
        return 0.0..1.0;
    }
    let pad = if hi > lo { 0.05 * (hi - lo) } else { (0.1 * lo.abs()).max(1e-3) };
    lo - pad..hi + pad
}

/// One line of a panel.
struct Line<'a> {
    /// Legend text (none for an unnamed line).
    name: String,
    color: RGBColor,
    width: u32,
    points: &'a [(f64, f64)],
}

/// A translucent band between two curves of the same x.
struct Band {
    color: RGBColor,
    lower: Vec<(f64, f64)>,
    upper: Vec<(f64, f64)>,
}

/// At most `max` of `points`, evenly spaced, the last one kept (an SVG line of 10 000 episodes
/// shows no more than one of 2 000).
fn thin(points: &[(f64, f64)], max: usize) -> Vec<(f64, f64)> {
    if points.len() <= max {
        return points.to_vec();
    }
    let step = points.len().div_ceil(max);
    let mut out: Vec<(f64, f64)> = points.iter().step_by(step).copied().collect();
    if out.last() != points.last() {
        out.extend(points.last());
    }
    out
}

/// Points drawn per curve at most: more than a panel has pixels across.
const MAX_POINTS: usize = 1000;

/// A panel titled `title`: `bands` under `lines` against `x_label`, y over `y_range` (default:
/// the data's), with a legend of the named lines inside the plot when `legend`.
fn chart(
    area: &Area<'_>,
    title: &str,
    x_label: &str,
    lines: &[Line<'_>],
    bands: &[Band],
    y_range: Option<Range<f64>>,
    legend: bool,
) -> Result<(), DrawingAreaErrorKind<std::io::Error>> {
    let all = || {
        let band = bands.iter().flat_map(|b| b.lower.iter().chain(&b.upper));
        lines.iter().flat_map(|s| s.points.iter()).chain(band).copied()
    };
    let xs = padded(all().map(|p| p.0));
    let ys = y_range.unwrap_or_else(|| padded(all().map(|p| p.1)));
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 17).into_font().color(&INK))
        .margin(10)
        .x_label_area_size(34)
        .y_label_area_size(62)
        .build_cartesian_2d(xs, ys)?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .light_line_style(RGBColor(242, 242, 242))
        .bold_line_style(RGBColor(215, 215, 215))
        .label_style(("sans-serif", 12))
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_label_formatter(&|y| short(*y))
        .draw()?;
    if lines.iter().all(|s| s.points.is_empty()) {
        let (w, h) = area.dim_in_pixel();
        area.draw(&Text::new("no data yet", (w as i32 / 2 - 30, h as i32 / 2), ("sans-serif", 14)))?;
        return Ok(());
    }
    for band in bands {
        let mut outline = thin(&band.lower, MAX_POINTS);
        outline.extend(thin(&band.upper, MAX_POINTS).into_iter().rev());
        chart.draw_series(std::iter::once(Polygon::new(outline, band.color.mix(0.13).filled())))?;
    }
    for line in lines {
        let points = thin(line.points, MAX_POINTS);
        if points.len() <= 30 {
            chart.draw_series(points.iter().map(|&p| Circle::new(p, 2, line.color.filled())))?;
        }
        let drawn = chart.draw_series(LineSeries::new(points, line.color.stroke_width(line.width)))?;
        if !line.name.is_empty() {
            let c = line.color;
            drawn
                .label(line.name.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(3)));
        }
    }
    if legend {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(200, 200, 200))
            .label_font(("sans-serif", 12))
            .position(SeriesLabelPosition::LowerRight)
            .draw()?;
    }
    Ok(())
}

/// A tick label: few digits, scientific for very small or large magnitudes.
fn short(y: f64) -> String {
    let a = y.abs();
    if a != 0.0 && !(1e-3..1e5).contains(&a) {
        format!("{y:.1e}")
    } else {
        format!("{y:.3}").trim_end_matches('0').trim_end_matches('.').to_string()
    }
}

/// The training curves, 2 × 4 panels.
fn draw_training(panels: &[Panel], title: &str, path: &Path) -> Result<()> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (1600, 760)).into_drawing_area();
        let draw = || -> Result<(), DrawingAreaErrorKind<std::io::Error>> {
            root.fill(&WHITE)?;
            let root =
                root.titled(&format!("training curves · {title}"), ("sans-serif", 22).into_font().color(&INK))?;
            for (area, panel) in root.split_evenly((2, 4)).iter().zip(panels) {
                let lines: Vec<Line<'_>> = panel
                    .series
                    .iter()
                    .enumerate()
                    .map(|(k, s)| Line {
                        name: s.name.to_string(),
                        color: COLORS[3 + k % 5],
                        // Wider first, so a second series on top of it leaves it visible.
                        width: if k == 0 && panel.series.len() > 1 { 4 } else { 2 },
                        points: &s.points,
                    })
                    .collect();
                // Rates on their whole scale.
                let rates = panel.series.iter().all(|s| s.name.contains("rate") || s.name.contains("maximum"));
                chart(area, panel.title, "update", &lines, &[], rates.then_some(-0.03..1.03), lines.len() > 1)?;
            }
            root.present()
        };
        draw().map_err(|e| anyhow!("could not draw {}: {e}", path.display()))?;
    }
    std::fs::write(path, svg).with_context(|| format!("cannot write {}", path.display()))
}

/// Trailing moving mean over `w` points.
fn moving_mean(points: &[(f64, f64)], w: usize) -> Vec<(f64, f64)> {
    let mut sum = 0.0;
    points
        .iter()
        .enumerate()
        .map(|(k, &(x, y))| {
            sum += y;
            if k >= w {
                sum -= points[k - w].1;
            }
            (x, sum / (k + 1).min(w) as f64)
        })
        .collect()
}

/// Points of a curve, `(x, y)`.
type Points = Vec<(f64, f64)>;

/// The `lo` and `hi` quantiles of the last `w` points at each point.
fn moving_band(points: &[(f64, f64)], w: usize, lo: f64, hi: f64) -> (Points, Points) {
    let mut window: Vec<f64> = Vec::with_capacity(w);
    let (mut lower, mut upper) = (Vec::with_capacity(points.len()), Vec::with_capacity(points.len()));
    for (k, &(x, _)) in points.iter().enumerate() {
        window.clear();
        window.extend(points[(k + 1).saturating_sub(w)..=k].iter().map(|p| p.1));
        window.sort_by(f64::total_cmp);
        let at = |q: f64| window[((window.len() - 1) as f64 * q).round() as usize];
        lower.push((x, at(lo)));
        upper.push((x, at(hi)));
    }
    (lower, upper)
}

/// The paper's Fig. 3: r_logic and r_idle (or the `terms` asked for) per robot against
/// episodes, side by side, under one legend of the robots.
fn draw_fig3(robots: &[RobotCurves], terms: &[String], title: &str, path: &Path) -> Result<()> {
    let n = robots.first().map_or(0, |r| r.terms[0].len());
    let w = (n / 25).clamp(1, 200);
    let mut svg = String::new();
    {
        let width = 700 * terms.len().max(2) as u32;
        let root = SVGBackend::with_string(&mut svg, (width, 600)).into_drawing_area();
        let draw = || -> Result<(), DrawingAreaErrorKind<std::io::Error>> {
            root.fill(&WHITE)?;
            let head = format!("Fig. 3 · cumulative reward of each robot per episode · {title}");
            let root = root.titled(&head, ("sans-serif", 22).into_font().color(&INK))?;
            let (key, panels) = root.split_vertically(34);
            let mut x = 70;
            for (i, r) in robots.iter().enumerate() {
                let c = COLORS[i % COLORS.len()];
                key.draw(&PathElement::new(vec![(x, 14), (x + 24, 14)], c.stroke_width(3)))?;
                key.draw(&Text::new(r.label.clone(), (x + 30, 6), ("sans-serif", 15).into_font().color(&INK)))?;
                x += 60 + 9 * r.label.len() as i32;
            }
            let note = if w > 1 {
                format!(
                    "lines: mean of the last {w} episodes, bands: their middle half; {n} episodes in \
                     arrival order"
                )
            } else {
                format!("{n} episodes in arrival order")
            };
            key.draw(&Text::new(note, (x + 20, 6), ("sans-serif", 14).into_font().color(&RGBColor(110, 110, 110))))?;
            let areas = panels.split_evenly((1, terms.len()));
            for (k, (area, term)) in areas.iter().zip(terms).enumerate() {
                let name = format!("r_{term}");
                let smooth: Vec<Vec<(f64, f64)>> = robots.iter().map(|r| moving_mean(&r.terms[k], w)).collect();
                let color = |i: usize| COLORS[i % COLORS.len()];
                let lines: Vec<Line<'_>> = robots
                    .iter()
                    .enumerate()
                    .map(|(i, r)| Line { name: r.label.clone(), color: color(i), width: 2, points: &smooth[i] })
                    .collect();
                let bands: Vec<Band> = if w > 1 {
                    robots
                        .iter()
                        .enumerate()
                        .map(|(i, r)| {
                            let (lower, upper) = moving_band(&r.terms[k], w, 0.25, 0.75);
                            Band { color: color(i), lower, upper }
                        })
                        .collect()
                } else {
                    Vec::new()
                };
                chart(area, &format!("{name} return of each robot"), "episode", &lines, &bands, None, false)?;
            }
            root.present()
        };
        draw().map_err(|e| anyhow!("could not draw {}: {e}", path.display()))?;
    }
    std::fs::write(path, svg).with_context(|| format!("cannot write {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moving_mean_trails_over_its_window() {
        let pts: Vec<(f64, f64)> = [1.0, 3.0, 5.0, 7.0].iter().enumerate().map(|(i, &y)| (i as f64, y)).collect();
        let m: Vec<f64> = moving_mean(&pts, 2).into_iter().map(|p| p.1).collect();
        assert_eq!(m, [1.0, 2.0, 4.0, 6.0]);
        assert_eq!(moving_mean(&pts, 1), pts);
    }

    #[test]
    fn moving_band_takes_quantiles_of_the_window() {
        let pts: Vec<(f64, f64)> = (0..10).map(|i| (i as f64, i as f64)).collect();
        let (lo, hi) = moving_band(&pts, 5, 0.0, 1.0);
        assert_eq!((lo[9].1, hi[9].1), (5.0, 9.0));
        assert_eq!((lo[0].1, hi[0].1), (0.0, 0.0));
        let (lo, hi) = moving_band(&pts, 5, 0.25, 0.75);
        assert_eq!((lo[9].1, hi[9].1), (6.0, 8.0));
    }

    #[test]
    fn thin_keeps_the_ends_and_at_most_about_max() {
        let pts: Vec<(f64, f64)> = (0..10_001).map(|i| (i as f64, 0.0)).collect();
        let t = thin(&pts, 2000);
        assert!(t.len() <= 2001, "{}", t.len());
        assert_eq!((t[0], *t.last().unwrap()), (pts[0], pts[10_000]));
        assert_eq!(thin(&pts[..5], 2000).len(), 5);
    }

    #[test]
    fn ranges_have_room_even_for_one_value() {
        let r = padded([2.0].into_iter());
        assert!(r.start < 2.0 && r.end > 2.0);
        assert_eq!(padded(std::iter::empty()), 0.0..1.0);
        let r = padded([0.0, 10.0].into_iter());
        assert!((r.start + 0.5).abs() < 1e-9 && (r.end - 10.5).abs() < 1e-9);
    }

    #[test]
    fn an_unfinished_last_line_is_skipped_and_a_bad_one_named() {
        #[derive(Debug, serde::Deserialize)]
        struct A {
            a: u32,
        }
        let dir = std::env::temp_dir().join(format!("sitecrew-plot-jsonl-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("x.jsonl");
        std::fs::write(&path, "{\"a\":1}\n\n{\"a\":2}\n{\"a\":").unwrap();
        let lines = read_jsonl::<A>(&path, "an a").unwrap();
        assert_eq!(lines.iter().map(|l| (l.0, l.1.a)).collect::<Vec<_>>(), [(1, 1), (3, 2)]);
        std::fs::write(&path, "{\"a\":1}\n{\"b\":2}\n").unwrap();
        let err = read_jsonl::<A>(&path, "an a").unwrap_err().to_string();
        assert!(err.contains("x.jsonl:2: not an a") && err.contains("`a`"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_metrics_file_of_the_learner_gives_one_point_per_update_and_panel() {
        use sitecrew_learner::metrics::{EpisodeSummary, FinalLine};
        let dir = std::env::temp_dir().join(format!("sitecrew-plot-metrics-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("metrics.jsonl");
        let line = |update: u64, window: u64| {
            let m = UpdateLine {
                update,
                samples_per_s: 10.0,
                episodes: EpisodeSummary { window, success_rate: 0.5, ..EpisodeSummary::default() },
                ..UpdateLine::default()
            };
            serde_json::to_string(&MetricsLine::Update(Box::new(m))).unwrap()
        };
        let fin = serde_json::to_string(&MetricsLine::Final(FinalLine { is_final: true, ..FinalLine::default() }));
        std::fs::write(&path, format!("{}\n{}\n{}\n", line(1, 0), line(2, 3), fin.unwrap())).unwrap();
        let (panels, updates) = read_metrics(&path).unwrap();
        assert_eq!(updates, 2);
        let success = &panels[1].series[0].points;
        assert_eq!(success, &vec![(2.0, 0.5)], "no episode data before the first episode");
        assert_eq!(panels[7].series[0].points, vec![(1.0, 10.0), (2.0, 10.0)]);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
