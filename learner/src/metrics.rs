//! The learner's records, typed: what it appends to `metrics.jsonl` (one [`UpdateLine`] per PPO
//! update, one [`FinalLine`] when it stops) and to `episodes.jsonl` (one [`EpisodeLine`] per
//! finished episode). The learner writes these structs and `sitecrew train`, `status`, `plot` and
//! `bench` read them back, so a renamed or retyped field fails to compile instead of reading as
//! a silent zero.
//!
//! It **receives** the learner's counters ([`crate::gather::Accounting`]), a window of finished
//! episodes and the statistics of an update ([`UpdateStats`]); it **produces** the serde structs.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::gather::Accounting;
use crate::ppo::UpdateStats;

/// Chunks refused, by reason (their sum is [`ChunkCounts::rejected`]).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RejectedByReason {
    /// By the bus check: schema, layout, size, header.
    pub header: u64,
    /// A NaN or infinity anywhere.
    pub non_finite: u64,
    /// A task choice out of range or forbidden by its own mask, or a flag other than 0 or 1.
    pub action: u64,
    /// A per-step policy version outside the header's range.
    pub version: u64,
    /// An actor id claimed by a second publisher (see [`crate::gather::Senders`]).
    pub sender: u64,
}

/// The chunk accounting of a metrics line (see [`Accounting`] for what each counts).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct ChunkCounts {
    /// Chunks received with a valid header.
    pub received: u64,
    /// Chunks that went into an update.
    pub used: u64,
    /// Chunks dropped for policy lag.
    pub dropped_lag: u64,
    /// Chunks refused as invalid.
    pub rejected: u64,
    /// Chunks received twice.
    pub duplicates: u64,
    /// A joined host's chunks received again from its bridge's spool.
    pub resent: u64,
    /// Chunks missing in a sequence.
    pub missing: u64,
    /// Actor restarts seen.
    pub incarnations: u64,
    /// Chunks received after the stop, or gathered for an update that never ran.
    pub unused_at_stop: u64,
    /// Chunks acted by a version the learner has not reached.
    pub ahead: u64,
    /// Chunks a previous learner received after its last checkpoint.
    pub lost_with_learner: u64,
    /// [`Self::rejected`] by reason.
    pub rejected_by_reason: RejectedByReason,
    /// Episode stats refused as invalid.
    pub episodes_rejected: u64,
}

impl From<&Accounting> for ChunkCounts {
    fn from(a: &Accounting) -> Self {
        Self {
            received: a.received,
            used: a.used,
            dropped_lag: a.dropped_lag,
            rejected: a.rejected,
            duplicates: a.duplicates,
            resent: a.resent,
            missing: a.missing,
            incarnations: a.incarnations,
            unused_at_stop: a.unused_at_stop,
            ahead: a.ahead,
            lost_with_learner: a.lost_with_learner,
            rejected_by_reason: RejectedByReason {
                header: a.rejected_header,
                non_finite: a.rejected_non_finite,
                action: a.rejected_action,
                version: a.rejected_version,
                sender: a.rejected_sender,
            },
            episodes_rejected: a.episodes_rejected,
        }
    }
}

/// The last finished episodes (up to 100) of a metrics line, as means.
#[derive(Debug, Default, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    /// Episodes finished so far.
    pub episodes: u64,
    /// Episodes in the window (0 until the first one finishes: the means are then no data).
    pub window: u64,
    /// Share that succeeded.
    pub success_rate: f64,
    /// Share with a collision.
    pub collision_rate: f64,
    /// Share with every task done and no −b/−c choice (team r_logic at its maximum).
    pub logic_max_rate: f64,
    /// Mean team return.
    pub mean_return: f64,
    /// Mean makespan, seconds.
    pub mean_makespan_s: f64,
    /// Mean distance driven by the team, metres.
    pub mean_distance_m: f64,
    /// Mean share of robot-time spent idle.
    pub idle_fraction: f64,
    /// Mean logic violations per episode.
    pub logic_violations: f64,
    /// Mean return per robot and reward term.
    pub robot_term_returns: Vec<Vec<f64>>,
}

/// One line of `metrics.jsonl` per PPO update.
#[derive(Debug, Default, Clone, PartialEq, Serialize, Deserialize)]
pub struct UpdateLine {
    /// Updates done by the run (counting those before a resume).
    pub update: u64,
    /// The version the update published.
    pub policy_version: u64,
    /// Seconds since the run started (counting those before a resume).
    pub elapsed_s: f64,
    /// Robot-steps consumed by the run.
    pub samples: u64,
    /// `samples / elapsed_s`.
    pub samples_per_s: f64,
    /// Seconds gathering this update's batch.
    pub gather_s: f64,
    /// Seconds in the update.
    pub update_s: f64,
    /// Mean policy lag of the chunks of the batch (versions).
    pub lag_mean: u64,
    /// Largest policy lag of the chunks of the batch.
    pub lag_max: u64,
    /// What the update did.
    pub stats: UpdateStats,
    /// Chunk accounting so far.
    pub chunks: ChunkCounts,
    /// The last finished episodes.
    pub episodes: EpisodeSummary,
}

/// The last line of `metrics.jsonl`, written when the learner stops.
#[derive(Debug, Default, Clone, PartialEq, Serialize, Deserialize)]
pub struct FinalLine {
    /// Always true: what tells this line from an [`UpdateLine`].
    #[serde(rename = "final")]
    pub is_final: bool,
    /// The last version published.
    pub policy_version: u64,
    /// Chunk accounting at the stop (everything the actors sent is counted).
    pub chunks: ChunkCounts,
}

/// A line of `metrics.jsonl`: a [`FinalLine`] when it has the `final` key, else an
/// [`UpdateLine`]. A line of neither shape is an error naming the first key that is missing or
/// of the wrong type.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum MetricsLine {
    /// The stop's accounting.
    Final(FinalLine),
    /// An update.
    Update(Box<UpdateLine>),
}

impl<'de> Deserialize<'de> for MetricsLine {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        let v = serde_json::Value::deserialize(d)?;
        let is_final = v.get("final").is_some();
        let template = if is_final {
            serde_json::to_value(FinalLine::default())
        } else {
            serde_json::to_value(UpdateLine::default())
        }
        .map_err(D::Error::custom)?;
        if let Some(why) = first_mismatch(&v, &template, "") {
            return Err(D::Error::custom(why));
        }
        if is_final {
            FinalLine::deserialize(v).map(MetricsLine::Final).map_err(D::Error::custom)
        } else {
            UpdateLine::deserialize(v).map(|u| MetricsLine::Update(Box::new(u))).map_err(D::Error::custom)
        }
    }
}

/// Where `v` departs from the shape of `template` (a serialized default): the dotted path of the
/// first key it lacks or holds with another JSON type. `null` stands for a number that is not
/// finite.
fn first_mismatch(v: &serde_json::Value, template: &serde_json::Value, path: &str) -> Option<String> {
    use serde_json::Value;
    match (template, v) {
        (Value::Object(t), Value::Object(o)) => t.iter().find_map(|(k, tv)| {
            let p = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
            match o.get(k) {
                None if tv.is_null() => None,
                None => Some(format!("no `{p}`")),
                Some(ov) => first_mismatch(ov, tv, &p),
            }
        }),
        (Value::Null, _)
        | (Value::Number(_), Value::Number(_) | Value::Null)
        | (Value::Bool(_), Value::Bool(_))
        | (Value::String(_), Value::String(_))
        | (Value::Array(_), Value::Array(_)) => None,
        (t, other) => {
            let kind = match t {
                Value::Number(_) => "a number",
                Value::Bool(_) => "true or false",
                Value::String(_) => "a string",
                Value::Array(_) => "a list",
                _ => "an object",
            };
            Some(format!("`{path}` is {other}, not {kind}"))
        }
    }
}

/// Reads a float that JSON may hold as `null` (serde_json writes NaN and ±∞ so) as NaN.
pub fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
    Ok(Option::<f32>::deserialize(d)?.unwrap_or(f32::NAN))
}

/// One robot of an [`EpisodeLine`].
#[derive(Debug, Default, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotLine {
    /// Robot index in the scenario.
    pub robot: u32,
    /// Its role, where the run's roles are fixed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub role: Option<String>,
    /// Its return per reward term, by the term's name.
    pub returns: BTreeMap<String, f32>,
}

/// One line of `episodes.jsonl`: who ran an episode, how it ended, each robot's returns.
#[derive(Debug, Default, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeLine {
    /// Actor id.
    pub actor: u32,
    /// The actor's incarnation.
    pub incarnation: u32,
    /// Environment of the actor.
    pub env: u32,
    /// Episode count of that environment.
    pub episode: u64,
    /// Policy version at the episode's end.
    pub policy_version: u64,
    /// Whether every task was done.
    pub success: bool,
    /// `done`, `collision`, `timeout` or `running`.
    pub end_reason: String,
    /// Steps simulated.
    pub steps: u32,
    /// Seconds simulated.
    pub duration_s: f32,
    /// Seconds until the last task was done.
    pub makespan_s: f32,
    /// Metres driven by the team.
    pub distance_m: f32,
    /// Distance over the shortest paths of the legs.
    pub distance_ratio: f32,
    /// Share of robot-time spent idle.
    pub idle_fraction: f32,
    /// Tasks done.
    pub tasks_done: u32,
    /// Tasks of the episode.
    pub tasks_total: u32,
    /// Contacts by kind (robot, wall, obstacle, moving).
    pub collisions: BTreeMap<String, u32>,
    /// Robot-steps whose drive the safety layer's protective stop replaced by a stop.
    #[serde(default)]
    pub protective_stops: u32,
    /// −b and −c choices.
    pub logic_violations: u32,
    /// −b choices (a task before its predecessors).
    pub wrong_order: u32,
    /// −c choices (no task behind the slot).
    pub no_task: u32,
    /// Sum of every robot's return.
    pub team_return: f32,
    /// Each robot's returns.
    pub robots: Vec<RobotLine>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn update_and_final_lines_read_back_as_what_was_written() {
        let mut acct = Accounting { received: 7, used: 5, rejected: 2, rejected_action: 2, ..Accounting::default() };
        acct.missing = 1;
        let update = UpdateLine {
            update: 3,
            policy_version: 3,
            samples: 96,
            chunks: ChunkCounts::from(&acct),
            episodes: EpisodeSummary { window: 2, success_rate: 0.5, ..EpisodeSummary::default() },
            ..UpdateLine::default()
        };
        let fin = FinalLine { is_final: true, policy_version: 3, chunks: ChunkCounts::from(&acct) };
        let lines = [
            serde_json::to_string(&MetricsLine::Update(Box::new(update.clone()))).unwrap(),
            serde_json::to_string(&MetricsLine::Final(fin.clone())).unwrap(),
        ];
        let v: serde_json::Value = serde_json::from_str(&lines[0]).unwrap();
        assert_eq!(v["chunks"]["rejected_by_reason"]["action"], 2);
        assert_eq!(v["episodes"]["success_rate"], 0.5);
        let back: Vec<MetricsLine> = lines.iter().map(|l| serde_json::from_str(l).unwrap()).collect();
        assert_eq!(back, vec![MetricsLine::Update(Box::new(update)), MetricsLine::Final(fin)]);
    }

    #[test]
    fn a_line_of_another_shape_names_the_key_and_a_diverged_statistic_reads_as_nan() {
        let mut v = serde_json::to_value(MetricsLine::Update(Box::default())).unwrap();
        v["stats"]["entropy"] = serde_json::json!("high");
        let err = serde_json::from_value::<MetricsLine>(v.clone()).unwrap_err().to_string();
        assert!(err.contains("`stats.entropy` is \"high\", not a number"), "{err}");
        v["stats"].as_object_mut().unwrap().remove("entropy");
        let err = serde_json::from_value::<MetricsLine>(v.clone()).unwrap_err().to_string();
        assert!(err.contains("no `stats.entropy`"), "{err}");
        let stats = UpdateStats { policy_loss: f32::NAN, ..UpdateStats::default() };
        let line = MetricsLine::Update(Box::new(UpdateLine { stats, ..UpdateLine::default() }));
        let text = serde_json::to_string(&line).unwrap();
        assert!(text.contains("\"policy_loss\":null"), "{text}");
        let MetricsLine::Update(back) = serde_json::from_str(&text).unwrap() else { panic!("not an update") };
        assert!(back.stats.policy_loss.is_nan());
        let err = serde_json::from_str::<MetricsLine>("{\"final\":true}").unwrap_err().to_string();
        assert!(err.contains("no `chunks`"), "{err}");
    }
}
