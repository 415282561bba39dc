//! Finished episodes, actors → learner/orchestrator: one fixed-size [`EpisodeStat`] per episode.
//!
//! Lossless with a large buffer: safe overflow off and `RetryUntilDelivered`, with room for
//! [`STATS_BUFFER`] records per actor, so an actor only waits when a reader has fallen that far
//! behind (the rollout service has usually throttled it long before). Records sent while no
//! subscriber is connected reach nobody.

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use crate::error::{IpcError, Result, check_schema};
use crate::run::{Channel, IpcContext};

/// Robots an [`EpisodeStat`] has room for.
pub const MAX_ROBOTS: usize = 16;
/// Reward terms an [`EpisodeStat`] has room for.
pub const MAX_TERMS: usize = 10;
/// Records that may wait per actor before it waits.
pub const STATS_BUFFER: usize = 256;
/// Actors (publishers) the service takes.
pub const MAX_STATS_PUBLISHERS: usize = 64;

/// `end_reason`: still running (never sent).
pub const END_RUNNING: u32 = 0;
/// `end_reason`: every task done (terminated, success).
pub const END_DONE: u32 = 1;
/// `end_reason`: a collision ended it (terminated, failure).
pub const END_COLLISION: u32 = 2;
/// `end_reason`: the maximum duration ran out (truncated).
pub const END_TIMEOUT: u32 = 3;

/// Metrics of one finished episode of one environment of one actor. `#[repr(C)]`, 752 bytes.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct EpisodeStat {
    /// [`crate::SCHEMA_VERSION`] of the sender (filled by [`EpisodePublisher::send`]).
    pub schema_version: u32,
    /// Actor that ran it.
    pub actor_id: u32,
    /// Life of that actor.
    pub incarnation: u32,
    /// Environment index within the actor's `VecEnv`.
    pub env: u32,
    /// 1 when every task was done, else 0.
    pub success: u32,
    /// [`END_DONE`], [`END_COLLISION`] or [`END_TIMEOUT`].
    pub end_reason: u32,
    /// Robots in the episode (≤ [`MAX_ROBOTS`]).
    pub n_robots: u32,
    /// Reward terms (≤ [`MAX_TERMS`]).
    pub n_terms: u32,
    /// Steps taken.
    pub steps: u32,
    /// Tasks done.
    pub tasks_done: u32,
    /// Tasks in the schedule.
    pub tasks_total: u32,
    /// Task choices penalized as wrong order (−b).
    pub wrong_order: u32,
    /// Task choices penalized as no task (−c).
    pub no_task: u32,
    /// Contacts by kind: robot, wall, obstacle, moving (the env's `COLLISION_KINDS`).
    pub collisions: [u32; 4],
    /// Robot-steps whose drive the safety layer replaced by a stop: the env's
    /// `EpisodeMetrics::protective_stops` and `lane_gate_stops` together.
    pub protective_stops: u32,
    /// Policy version that was acting when the episode ended.
    pub policy_version: u64,
    /// Per-actor episode counter.
    pub episode: u64,
    /// Time the last task was done (s).
    pub makespan_s: f32,
    /// Simulated duration (s).
    pub duration_s: f32,
    /// Metres driven by all robots.
    pub distance_m: f32,
    /// Driven over shortest distance on legs that reached their goal (1 is optimal).
    pub distance_ratio: f32,
    /// Mean fraction of time without a task.
    pub idle_fraction: f32,
    /// Team return (all robots, all terms).
    pub team_return: f32,
    /// Return per robot and term: `returns[robot * MAX_TERMS + term]`.
    pub returns: [f32; MAX_ROBOTS * MAX_TERMS],
}

impl Default for EpisodeStat {
    fn default() -> Self {
        Self {
            schema_version: 0,
            actor_id: 0,
            incarnation: 0,
            env: 0,
            success: 0,
            end_reason: END_RUNNING,
            n_robots: 0,
            n_terms: 0,
            steps: 0,
            tasks_done: 0,
            tasks_total: 0,
            wrong_order: 0,
            no_task: 0,
            collisions: [0; 4],
            protective_stops: 0,
            policy_version: 0,
            episode: 0,
            makespan_s: 0.0,
            duration_s: 0.0,
            distance_m: 0.0,
            distance_ratio: 0.0,
            idle_fraction: 0.0,
            team_return: 0.0,
            returns: [0.0; MAX_ROBOTS * MAX_TERMS],
        }
    }
}

impl EpisodeStat {
    /// The return of `robot` for reward `term`.
    pub fn robot_return(&self, robot: usize, term: usize) -> f32 {
        self.returns[robot * MAX_TERMS + term]
    }

    /// Sets the return of `robot` for reward `term`.
    pub fn set_robot_return(&mut self, robot: usize, term: usize, value: f32) {
        self.returns[robot * MAX_TERMS + term] = value;
    }

    /// Logic violations (wrong order + no task).
    pub fn logic_violations(&self) -> u32 {
        self.wrong_order + self.no_task
    }

    /// Checks a received record: schema version and counts within the arrays.
    pub fn validate(&self, schema_version: u32) -> Result<()> {
        check_schema(schema_version, self.schema_version)
            .map_err(|error| IpcError::Schema { service: "episode stat".into(), error })?;
        let bad =
            |field, expected: u64, got: u64| IpcError::InvalidMessage { message: "episode stat", field, expected, got };
        if self.n_robots as usize > MAX_ROBOTS {
            return Err(bad("n_robots (at most)", MAX_ROBOTS as u64, self.n_robots as u64));
        }
        if self.n_terms as usize > MAX_TERMS {
            return Err(bad("n_terms (at most)", MAX_TERMS as u64, self.n_terms as u64));
        }
        if self.end_reason > END_TIMEOUT {
            return Err(bad("end_reason (at most)", END_TIMEOUT as u64, self.end_reason as u64));
        }
        let done = (self.end_reason == END_DONE) as u64;
        if self.success as u64 != done {
            return Err(bad("success (1 exactly when end_reason is done)", done, self.success as u64));
        }
        if self.tasks_done > self.tasks_total {
            return Err(bad("tasks_done (at most tasks_total)", self.tasks_total as u64, self.tasks_done as u64));
        }
        let non_negative = [
            ("makespan_s", self.makespan_s),
            ("duration_s", self.duration_s),
            ("distance_m", self.distance_m),
            ("distance_ratio", self.distance_ratio),
            ("idle_fraction", self.idle_fraction),
        ];
        for (field, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(IpcError::InvalidValue { message: "episode stat", field, value: v.to_string() });
            }
        }
        if !self.team_return.is_finite() {
            let value = self.team_return.to_string();
            return Err(IpcError::InvalidValue { message: "episode stat", field: "team_return", value });
        }
        if let Some(&v) = self.returns.iter().find(|v| !v.is_finite()) {
            return Err(IpcError::InvalidValue { message: "episode stat", field: "returns", value: v.to_string() });
        }
        Ok(())
    }
}

type Factory = PubSubFactory<ipc::Service, EpisodeStat, ()>;

fn open_episodes(ctx: &IpcContext) -> Result<Factory> {
    ctx.check_peer_schema(Channel::Episodes, MessagingPattern::PublishSubscribe)?;
    let name = ctx.iox_service_name(Channel::Episodes)?;
    ctx.node()
        .service_builder(&name)
        .publish_subscribe::<EpisodeStat>()
        .enable_safe_overflow(false)
        .history_size(0)
        .subscriber_max_buffer_size(STATS_BUFFER)
        .subscriber_max_borrowed_samples(2)
        .max_publishers(MAX_STATS_PUBLISHERS)
        .max_subscribers(2)
        .max_nodes(MAX_STATS_PUBLISHERS + 10)
        .open_or_create_with_attributes(&ctx.schema_verifier()?)
        .map_err(|e| IpcError::ipc(format!("open service {name}"), e))
}

/// An actor's end of the episode service.
#[derive(Debug)]
pub struct EpisodePublisher {
    schema_version: u32,
    publisher: Publisher<ipc::Service, EpisodeStat, ()>,
    _service: Factory,
}

impl EpisodePublisher {
    /// Opens (or creates) the run's episode service.
    pub fn new(ctx: &IpcContext) -> Result<Self> {
        let service = open_episodes(ctx)?;
        let publisher = service
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(|e| IpcError::ipc(format!("create a publisher on {}", ctx.service_name(Channel::Episodes)), e))?;
        Ok(Self { schema_version: ctx.schema_version(), publisher, _service: service })
    }

    /// Sends one record (its `schema_version` is set here); returns how many subscribers got it.
    pub fn send(&self, stat: &EpisodeStat) -> Result<usize> {
        let stat = EpisodeStat { schema_version: self.schema_version, ..*stat };
        self.publisher.send_copy(stat).map_err(|e| IpcError::ipc("send an episode stat", e))
    }
}

/// The learner's (or orchestrator's) end of the episode service.
#[derive(Debug)]
pub struct EpisodeSubscriber {
    schema_version: u32,
    subscriber: Subscriber<ipc::Service, EpisodeStat, ()>,
    _service: Factory,
}

impl EpisodeSubscriber {
    /// Opens (or creates) the run's episode service.
    pub fn new(ctx: &IpcContext) -> Result<Self> {
        let service = open_episodes(ctx)?;
        let subscriber =
            service.subscriber_builder().buffer_size(STATS_BUFFER).create().map_err(|e| {
                IpcError::ipc(format!("create a subscriber on {}", ctx.service_name(Channel::Episodes)), e)
            })?;
        Ok(Self { schema_version: ctx.schema_version(), subscriber, _service: service })
    }

    /// The next record, if one is waiting (validated; an invalid one is an error).
    pub fn receive(&self) -> Result<Option<EpisodeStat>> {
        let Some(sample) = self.subscriber.receive().map_err(|e| IpcError::ipc("receive an episode stat", e))? else {
            return Ok(None);
        };
        let stat = *sample.payload();
        stat.validate(self.schema_version)?;
        Ok(Some(stat))
    }

    /// Every record waiting: the valid ones appended to `out`, the invalid ones dropped; returns
    /// `(appended, dropped)`. Only a failure of the bus itself is an error.
    pub fn drain_into(&self, out: &mut Vec<EpisodeStat>) -> Result<(usize, usize)> {
        let (before, mut dropped) = (out.len(), 0);
        loop {
            match self.receive() {
                Ok(Some(stat)) => out.push(stat),
                Ok(None) => break,
                Err(IpcError::Schema { .. } | IpcError::InvalidMessage { .. } | IpcError::InvalidValue { .. }) => {
                    dropped += 1
                }
                Err(e) => return Err(e),
            }
        }
        Ok((out.len() - before, dropped))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn size_and_validation() {
        assert_eq!(size_of::<EpisodeStat>(), 752);
        let mut s = EpisodeStat {
            schema_version: 1,
            n_robots: 3,
            n_terms: 8,
            end_reason: END_DONE,
            success: 1,
            ..Default::default()
        };
        s.set_robot_return(2, 7, 1.5);
        assert_eq!(s.robot_return(2, 7), 1.5);
        assert_eq!(s.returns[2 * MAX_TERMS + 7], 1.5);
        assert!(s.validate(1).is_ok());
        let e = EpisodeStat { n_robots: 17, ..s }.validate(1).unwrap_err();
        assert!(e.to_string().contains("n_robots"), "{e}");
        for (bad, field) in [
            (EpisodeStat { success: 0, ..s }, "success"),
            (EpisodeStat { tasks_done: 4, tasks_total: 3, ..s }, "tasks_done"),
            (EpisodeStat { makespan_s: f32::NAN, ..s }, "makespan_s"),
            (EpisodeStat { duration_s: -1.0, ..s }, "duration_s"),
            (EpisodeStat { team_return: f32::INFINITY, ..s }, "team_return"),
        ] {
            let e = bad.validate(1).unwrap_err().to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
        let mut nan = s;
        nan.returns[5] = f32::NAN;
        assert!(nan.validate(1).unwrap_err().to_string().contains("returns"));
        let e = s.validate(2).unwrap_err().to_string();
        assert!(e.contains("schema version 2") && e.contains("schema version 1"), "{e}");
    }
}
