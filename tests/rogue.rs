//! A rogue process on a training run's bus: for 30 s it opens the run's services with the right
//! schema version and publishes every kind of bad message it can — chunks of the wrong size,
//! garbage headers, NaN in each field in turn, impossible or masked choices, fractional, future
//! and ancient policy versions, replayed and out-of-order sequence numbers, a live actor's
//! identity and a forged restart of another, bogus episode stats. The run must keep training
//! without a restart, account for every rogue message, let none reach a gradient, and keep the
//! real actors' accounting exact. A process the run did not start speaks for no actor: every
//! chunk with a valid header is refused as from the wrong sender, whatever its payload.

use std::time::{Duration, Instant};

use serde_json::Value;
use sitecrew_env::Scenario;
use sitecrew_ipc_schema::{
    Channel, EpisodePublisher, EpisodeStat, Field, Heartbeat, IpcContext, Request, RequestClient, RequestKind,
    RolloutDims, RolloutPublisher, StatusPublisher,
};

use crate::common;

/// What the rogue got delivered, by the disposition the learner must give it.
#[derive(Debug, Default)]
struct Sent {
    /// Refused by the bus check (size, header).
    header: u64,
    /// Refused as from a sender that does not speak for the actor: every other chunk (a NaN
    /// somewhere, impossible or masked choices, fractional, future and ancient versions,
    /// replayed sequence numbers, a live actor's identity, a forged restart).
    sender: u64,
    /// Episode stats that cannot be.
    episodes: u64,
}

#[test]
fn a_rogue_on_the_bus_is_refused_message_by_message_and_training_goes_on() {
    let _cores = common::beside();
    let dir = common::run_dir("rogue");
    let (child, s) = common::start_run(&dir, 2, &["--minutes", "3"]);
    let run = s["run"].as_str().unwrap().to_string();
    // Past the lag bound, so that a version-0 chunk is ancient.
    let s = common::wait_status(&dir, 60.0, "ten updates", |s| s["learner"]["policy_version"].as_u64().unwrap() >= 10);
    let v0 = s["learner"]["policy_version"].as_u64().unwrap();

    let scenario = Scenario::embedded("paper-simplified").unwrap();
    let (_, dims) = sitecrew_actor::process::dims_for(&scenario, 32, 32, 64).unwrap();
    let sent = rogue(&run, dims, Duration::from_secs(30));

    // Training went on through it, and goes on after it (the learner takes in what is left).
    let s = common::status(&dir).expect("the run still reports");
    assert_eq!(s["restarts"], 0, "the learner restarted: {s}");
    let v1 = s["learner"]["policy_version"].as_u64().unwrap();
    assert!(v1 > v0 + 10, "training stalled: {s}");
    common::wait_status(&dir, 60.0, "updates after the rogue", |s| {
        s["learner"]["policy_version"].as_u64().unwrap() > v1 + 3
    });
    let summary = common::terminate(child);
    assert_eq!(summary["restarts"], 0, "{summary}");

    let c = &common::final_chunks(&dir);
    let get = |v: &Value, k: &str| v[k].as_u64().unwrap_or_else(|| panic!("no `{k}` in {v}"));
    let why = &c["rejected_by_reason"];
    assert_eq!(
        [get(why, "header"), get(why, "non_finite"), get(why, "action"), get(why, "version"), get(why, "sender")],
        [sent.header, 0, 0, 0, sent.sender],
        "rejected by reason, rogue sent {sent:?}: {c}"
    );
    assert!(sent.header > 0 && sent.sender >= 100, "{sent:?}");
    assert_eq!([get(c, "duplicates"), get(c, "ahead"), get(c, "missing")], [0, 0, 0], "{c}");
    assert_eq!(get(c, "episodes_rejected"), sent.episodes, "{c}");
    // What was received is exactly the real actors' chunks.
    let real: u64 = (0..2)
        .flat_map(|i| common::json_lines(&dir.join(format!("actor-{i}.log"))))
        .filter_map(|l| l["chunks_sent"].as_u64())
        .sum();
    assert_eq!(get(c, "received"), real, "{c}");
    // Nothing of the rogue's reached an update: what was used came from the real actors.
    assert!(get(c, "used") <= real, "{c}");
    assert!(common::leftovers(&run).is_empty());
    std::fs::remove_dir_all(dir).ok();
}

/// Publishes bad messages on run `run` for `period`, one every 20 ms, each kind in turn.
fn rogue(run: &str, dims: RolloutDims, period: Duration) -> Sent {
    let ctx = IpcContext::new(run).unwrap();
    let connect = |p: &mut RolloutPublisher| p.wait_for_subscribers(1, Duration::from_secs(10)).unwrap();
    // Its own actor id (no real actor has it), a live actor's id and incarnation, a forged
    // restart of the other live actor, and chunks of another size.
    let mut own = RolloutPublisher::new(&ctx, dims, 50, 0).unwrap();
    let mut copy = RolloutPublisher::new(&ctx, dims, 0, 0).unwrap();
    let mut restart = RolloutPublisher::new(&ctx, dims, 1, 9).unwrap();
    let mut small = RolloutPublisher::new(&ctx, RolloutDims { envs: 3, ..dims }, 51, 0).unwrap();
    for p in [&mut own, &mut copy, &mut restart, &mut small] {
        connect(p);
    }
    let episodes = EpisodePublisher::new(&ctx).unwrap();
    let mut sent = Sent::default();
    let mut next_seq = 0u64;
    let (c, t_n) = (dims.choices as usize, dims.steps as usize);
    let start = Instant::now();
    let mut k = 0usize;
    while start.elapsed() < period {
        // A chunk whose every field is valid (all choices allowed, choice 0, version `version`),
        // then spoiled by `spoil`; sent with sequence number `seq`.
        let send = |p: &mut RolloutPublisher, seq: u64, version: f32, spoil: &dyn Fn(&mut [f32])| {
            let mut chunk = p.loan().unwrap();
            let layout = *chunk.layout();
            let payload = chunk.payload_mut();
            payload[layout.range(Field::Mask)].fill(1.0);
            payload[layout.range(Field::PolicyVersion)].fill(version);
            spoil(payload);
            chunk.header_mut().seq = seq;
            chunk.send().unwrap() > 0
        };
        let field_range = |f: Field| sitecrew_ipc_schema::RolloutLayout::new(dims).unwrap().range(f);
        let delivered = match k % 12 {
            // NaN in each field in turn.
            0 => {
                let f = Field::ALL[(k / 12) % Field::ALL.len()];
                let r = field_range(f);
                let ok = send(&mut own, next_seq, 20.0, &|p| p[r.start] = f32::NAN);
                (ok, &mut sent.sender)
            }
            1 => {
                let r = field_range(Field::Choice);
                (send(&mut own, next_seq, 20.0, &|p| p[r.start] = c as f32), &mut sent.sender)
            }
            2 => {
                let (rm, rc) = (field_range(Field::Mask), field_range(Field::Choice));
                let ok = send(&mut own, next_seq, 20.0, &|p| {
                    p[rm.start + 1] = 0.0;
                    p[rc.start] = 1.0;
                });
                (ok, &mut sent.sender)
            }
            3 => {
                let r = field_range(Field::Steered);
                (send(&mut own, next_seq, 20.0, &|p| p[r.start] = 2.0), &mut sent.sender)
            }
            4 => {
                let r = field_range(Field::PolicyVersion);
                (send(&mut own, next_seq, 20.0, &|p| p[r.start + t_n - 1] = 20.5), &mut sent.sender)
            }
            5 => (send(&mut own, next_seq, 1e9, &|_| {}), &mut sent.sender),
            6 => (send(&mut own, next_seq, 0.0, &|_| {}), &mut sent.sender),
            // Replayed and out-of-order: sequence numbers the learner has seen.
            7 => {
                let seq = next_seq.saturating_sub(1 + (k / 12) as u64 % 3);
                let ok = next_seq > 0 && send(&mut own, seq, 0.0, &|_| {});
                (ok, &mut sent.sender)
            }
            8 => (send(&mut copy, 1_000_000 + k as u64, 20.0, &|_| {}), &mut sent.sender),
            9 => (send(&mut restart, k as u64, 20.0, &|_| {}), &mut sent.sender),
            10 => {
                // The wrong size, or a right-sized chunk with a garbage header.
                let ok = if (k / 12).is_multiple_of(2) {
                    send(&mut small, k as u64, 20.0, &|_| {})
                } else {
                    let mut chunk = own.loan().unwrap();
                    for (i, x) in chunk.payload_mut().iter_mut().enumerate() {
                        *x = f32::from_bits((i as u32).wrapping_mul(2_654_435_761));
                    }
                    chunk.header_mut().layout_hash ^= 0x5a5a;
                    chunk.header_mut().seq = next_seq;
                    chunk.send().unwrap() > 0
                };
                (ok, &mut sent.header)
            }
            _ => {
                let bad = if (k / 12).is_multiple_of(2) {
                    EpisodeStat { n_robots: 99, ..EpisodeStat::default() }
                } else {
                    EpisodeStat { n_robots: 3, n_terms: 8, team_return: f32::NAN, ..EpisodeStat::default() }
                };
                (episodes.send(&bad).unwrap() > 0, &mut sent.episodes)
            }
        };
        let (ok, count) = delivered;
        if ok {
            *count += 1;
            // It numbers its own id's chunks as an actor would.
            if matches!(k % 12, 0..=6) {
                next_seq += 1;
            }
        }
        k += 1;
        std::thread::sleep(Duration::from_millis(20));
    }
    // Requests the learner and the orchestrator must refuse, and heartbeats that cannot be.
    let swap = Request::new(RequestKind::Swap, 0, "/nonexistent/checkpoint.safetensors");
    let unknown = Request { kind: 99, ..Request::new(RequestKind::Swap, 0, "") };
    let scale = Request::new(RequestKind::Scale, 1_000_000, "");
    for (channel, request) in
        [(Channel::LearnerRequests, swap), (Channel::LearnerRequests, unknown), (Channel::Requests, scale)]
    {
        let mut client = RequestClient::new(&ctx, channel).unwrap();
        let reply = client.call(&request, Duration::from_secs(10)).unwrap();
        assert!(!reply.is_ok(), "{channel:?} took {request:?}: {}", reply.text());
    }
    let mut status = StatusPublisher::new(&ctx).unwrap();
    for role in [0, 99] {
        status.send(&Heartbeat { role, id: 0, state: 77, ..Heartbeat::default() }).unwrap();
    }
    sent
}
