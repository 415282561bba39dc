//! iceoryx2 round trips between threads and processes. Every test uses its own run id (with the
//! process id in it), so parallel tests and parallel `cargo test` runs never meet.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command as Proc, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use sitecrew_ipc_schema::iceoryx2::prelude::*;
use sitecrew_ipc_schema::*;

const CHILD_ROLE: &str = "SITECREW_IPC_TEST_ROLE";
const CHILD_RUN: &str = "SITECREW_IPC_TEST_RUN";
const CHUNKS: u64 = 500;

fn dims() -> RolloutDims {
    RolloutDims { steps: 4, envs: 2, robots: 3, obs: 5, state: 7, choices: 4, drive: 2, terms: 3 }
}

fn model() -> ModelDims {
    ModelDims { obs: 5, state: 7, hidden: 8, choices: 4, drive: 2 }
}

/// A run id unique to this test in this process.
fn run_id(tag: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!("t{}-{}-{}", std::process::id(), N.fetch_add(1, Ordering::Relaxed), tag)
}

/// The known pattern of chunk `seq`: exact small integers.
fn pattern(seq: u64, i: usize) -> f32 {
    ((seq * 7919 + i as u64 * 31) % 65_521) as f32
}

/// Runs this test binary again as `role` for `run`, executing only `test`.
fn spawn_child(test: &str, role: &str, run: &str) -> Child {
    let exe = std::env::current_exe().expect("test binary path");
    Proc::new(exe)
        .args(["--exact", test, "--nocapture", "--test-threads=1"])
        .env(CHILD_ROLE, role)
        .env(CHILD_RUN, run)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn child")
}

/// Kills (if still running) and reaps a child on every exit path of a test.
struct Reap(Option<Child>);

impl Drop for Reap {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn assert_clean(run: &str) {
    let report = cleanup(run).expect("cleanup");
    assert_eq!(report.alive_nodes, 0, "{report:?}");
    let left = leftover_files(run).expect("list files");
    assert!(left.is_empty(), "files left for run {run}: {left:?} (cleanup: {report:?})");
}

/// Child half of `lossless_two_processes`: does nothing unless the parent started it.
#[test]
fn child_rollout_publisher() {
    if std::env::var(CHILD_ROLE).as_deref() != Ok("rollout-publisher") {
        return;
    }
    let run = std::env::var(CHILD_RUN).expect("run id");
    let ctx = IpcContext::new(&run).expect("context");
    let mut publisher = RolloutPublisher::new(&ctx, dims(), 7, 3).expect("publisher");
    publisher.wait_for_subscribers(1, Duration::from_secs(10)).expect("subscriber");
    let mut delivered = 0;
    for seq in 0..CHUNKS {
        let mut chunk = publisher.loan().expect("loan");
        assert_eq!(chunk.header().seq, seq);
        for (i, v) in chunk.payload_mut().iter_mut().enumerate() {
            *v = pattern(seq, i);
        }
        let layout = *chunk.layout();
        // Policy versions 10+seq .. 10+seq+T-1 per step.
        for (t, v) in chunk.payload_mut()[layout.range(Field::PolicyVersion)].iter_mut().enumerate() {
            *v = (10 + seq + t as u64) as f32;
        }
        delivered += chunk.send().expect("send");
    }
    println!("SENT {CHUNKS} DELIVERED {delivered}");
}

#[test]
fn lossless_two_processes() {
    let run = run_id("lossless");
    let ctx = IpcContext::new(&run).unwrap();
    let subscriber = RolloutSubscriber::new(&ctx, dims(), 2).unwrap();
    let layout = *subscriber.layout();
    let mut child = Reap(Some(spawn_child("child_rollout_publisher", "rollout-publisher", &run)));

    let mut tracker = SeqTracker::new();
    let mut received = 0u64;
    let deadline = Instant::now() + Duration::from_secs(20);
    while received < CHUNKS {
        assert!(Instant::now() < deadline, "only {received} chunks arrived");
        if !subscriber.wait_timeout(Duration::from_millis(100)).unwrap() {
            continue;
        }
        let Some(chunk) = subscriber.receive().unwrap() else { continue };
        let h = *chunk.header();
        assert_eq!((h.actor_id, h.incarnation), (7, 3));
        assert_eq!(tracker.observe(&h), SeqCheck::InOrder, "chunk {} after {received}", h.seq);
        assert_eq!(h.seq, received);
        assert_eq!((h.policy_version_min, h.policy_version_max), (10 + h.seq, 10 + h.seq + 3));
        let pv = layout.range(Field::PolicyVersion);
        for (i, &v) in chunk.payload().iter().enumerate() {
            let want = if pv.contains(&i) { (10 + h.seq + (i - pv.start) as u64) as f32 } else { pattern(h.seq, i) };
            assert_eq!(v, want, "chunk {} float {i}", h.seq);
        }
        received += 1;
        drop(chunk);
        // Read slowly for the first part so the 2-slot buffer is full and the child must wait.
        if received < 100 {
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    let mut c = child.0.take().unwrap();
    let mut line = String::new();
    let mut out = BufReader::new(c.stdout.take().unwrap());
    let mut summary = None;
    while out.read_line(&mut line).unwrap() > 0 {
        // libtest prints "test <name> ... " without a newline before the test's own output.
        if let Some(at) = line.find("SENT") {
            summary = Some(line[at..].trim().to_string());
        }
        line.clear();
    }
    let status = c.wait().unwrap();
    assert!(status.success(), "child failed: {status}");
    assert_eq!(summary.as_deref(), Some(format!("SENT {CHUNKS} DELIVERED {CHUNKS}").as_str()));
    assert!(subscriber.receive().unwrap().is_none(), "more chunks than were sent");
    assert_eq!(tracker.expected(7), Some(CHUNKS));
    drop(subscriber);
    drop(ctx);
    assert_clean(&run);
}

/// The same slow reader with safe overflow on loses chunks: the checks above can fail.
#[test]
fn chunks_in_flight_count_down_as_the_subscriber_takes_them() {
    let run = run_id("inflight");
    let ctx = IpcContext::new(&run).unwrap();
    let subscriber = RolloutSubscriber::new(&ctx, dims(), 4).unwrap();
    let mut publisher = RolloutPublisher::new(&ctx, dims(), 2, 0).unwrap();
    subscriber.connect().unwrap();
    publisher.wait_for_subscribers(1, Duration::from_secs(5)).unwrap();
    assert_eq!(publisher.in_flight().unwrap(), 0);
    for _ in 0..3 {
        assert_eq!(publisher.loan().unwrap().send().unwrap(), 1);
    }
    assert_eq!(publisher.in_flight().unwrap(), 3, "sent, none taken");
    assert!(!publisher.wait_in_flight(2, Duration::from_millis(20)).unwrap(), "times out");
    let first = subscriber.receive().unwrap().expect("a chunk");
    assert_eq!(first.header().seq, 0);
    // Taken (still held): the ack counts it, whatever the learner does with it next.
    assert!(publisher.wait_in_flight(2, Duration::from_secs(1)).unwrap());
    assert_eq!(publisher.in_flight().unwrap(), 2);
    drop(first);
    for _ in 0..2 {
        subscriber.receive().unwrap().expect("a chunk");
    }
    assert!(publisher.wait_in_flight(0, Duration::from_secs(1)).unwrap());
    // A subscriber that connects anew settles what the old one never took.
    publisher.loan().unwrap().send().unwrap();
    assert_eq!(publisher.in_flight().unwrap(), 1);
    drop(subscriber);
    let again = RolloutSubscriber::new(&ctx, dims(), 4).unwrap();
    publisher.wait_for_subscribers(1, Duration::from_secs(5)).unwrap();
    assert_eq!(publisher.in_flight().unwrap(), 0);
    drop((publisher, again, ctx));
    assert_clean(&run);
}

/// A bridge killed after it took a chunk off the bus and before it passed it on: the deferred
/// `Taken` ack never comes, the next subscriber's connection writes the chunk off, and the copy
/// the sender kept goes to it again with the same seq and payload.
#[test]
fn a_chunk_written_off_by_a_new_subscriber_is_sent_again_from_its_copy() {
    let run = run_id("resend");
    let ctx = IpcContext::new(&run).unwrap();
    let bridge = RolloutSubscriber::new(&ctx, dims(), 4).unwrap();
    bridge.defer_taken_acks();
    let mut publisher = RolloutPublisher::new(&ctx, dims(), 1000, 0).unwrap();
    bridge.connect().unwrap();
    publisher.wait_for_subscribers(1, Duration::from_secs(5)).unwrap();
    let mut chunk = publisher.loan().unwrap();
    for (i, x) in chunk.payload_mut().iter_mut().enumerate() {
        *x = pattern(0, i);
    }
    let mut copy = Vec::new();
    let (receivers, header) = chunk.send_keeping(Some(&mut copy)).unwrap();
    assert_eq!((receivers, header.seq), (1, 0));
    assert_eq!(copy.len(), publisher.layout().len());
    let taken = bridge.receive().unwrap().expect("the chunk");
    assert_eq!(taken.header().seq, 0);
    assert_eq!(publisher.take_written_off().unwrap(), None, "nothing written off while the bridge lives");
    drop((taken, bridge));
    let next = RolloutSubscriber::new(&ctx, dims(), 4).unwrap();
    next.connect().unwrap();
    publisher.wait_for_subscribers(1, Duration::from_secs(5)).unwrap();
    assert_eq!(publisher.take_written_off().unwrap(), Some(0..1));
    assert_eq!(publisher.take_written_off().unwrap(), None, "told once");
    assert_eq!(publisher.resend(&header, &copy).unwrap(), 1);
    let again = next.receive().unwrap().expect("the chunk again");
    assert_eq!((again.header().actor_id, again.header().seq), (1000, 0));
    assert!(again.payload().iter().enumerate().all(|(i, &x)| x == pattern(0, i)));
    // The sequence goes on where it was.
    assert_eq!(publisher.next_seq(), 1);
    drop((again, next, publisher, ctx));
    assert_clean(&run);
}

#[test]
fn lossy_mode_loses_chunks_and_the_tracker_sees_it() {
    let run = run_id("lossy");
    let ctx = IpcContext::new(&run).unwrap();
    let options = RolloutOptions { lossless: false, ..RolloutOptions::default() };
    let subscriber = RolloutSubscriber::with_options(&ctx, dims(), 2, options).unwrap();
    let mut publisher = RolloutPublisher::with_options(&ctx, dims(), 1, 0, options).unwrap();
    for _ in 0..5 {
        publisher.loan().unwrap().send().unwrap();
    }
    let mut tracker = SeqTracker::new();
    let mut seen = Vec::new();
    while let Some(chunk) = subscriber.receive().unwrap() {
        seen.push(tracker.observe(chunk.header()));
    }
    assert_eq!(seen, vec![SeqCheck::InOrder, SeqCheck::InOrder], "only the newest 2 of 5 survive");
    assert_eq!(tracker.expected(1), Some(5));
    drop((publisher, subscriber, ctx));
    assert_clean(&run);
}

#[test]
fn schema_mismatch_is_refused_naming_both_versions() {
    let run = run_id("schema");
    let old = IpcContext::new(&run).unwrap().with_schema_version(SCHEMA_VERSION + 1);
    let publisher = RolloutPublisher::new(&old, dims(), 0, 0).unwrap();
    let ours = IpcContext::new(&run).unwrap();
    let err = RolloutSubscriber::new(&ours, dims(), 2).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, IpcError::Schema { .. }), "{err:?}");
    assert!(msg.contains(&format!("schema version {SCHEMA_VERSION}")), "{msg}");
    assert!(msg.contains(&format!("schema version {}", SCHEMA_VERSION + 1)), "{msg}");
    assert!(msg.contains("rollouts"), "{msg}");
    let err = WeightsPublisher::new(&old, model()).and_then(|_| WeightsSubscriber::new(&ours, model())).unwrap_err();
    assert!(
        matches!(err, IpcError::Schema { error: SchemaError { ours, theirs }, .. } if ours == SCHEMA_VERSION && theirs == SCHEMA_VERSION + 1),
        "{err:?}"
    );
    drop((publisher, old, ours));

    // Same version at open, a tampered header in flight: refused as a value, not a panic.
    let ctx = IpcContext::new(&run).unwrap();
    let subscriber = RolloutSubscriber::new(&ctx, dims(), 4).unwrap();
    let mut publisher = RolloutPublisher::new(&ctx, dims(), 0, 0).unwrap();
    let mut chunk = publisher.loan().unwrap();
    chunk.header_mut().schema_version = SCHEMA_VERSION + 7;
    chunk.send().unwrap();
    let mut chunk = publisher.loan().unwrap();
    chunk.header_mut().layout_hash ^= 1;
    chunk.send().unwrap();
    publisher.loan().unwrap().send().unwrap();
    let msg = subscriber.receive().unwrap_err().to_string();
    let theirs = format!("schema version {}", SCHEMA_VERSION + 7);
    assert!(msg.contains(&theirs) && msg.contains(&format!("schema version {SCHEMA_VERSION}")), "{msg}");
    match subscriber.receive() {
        Err(IpcError::InvalidMessage { field: "layout_hash", .. }) => {}
        other => panic!("{other:?}"),
    }
    assert_eq!(subscriber.receive().unwrap().unwrap().header().seq, 2);
    drop((publisher, subscriber, ctx));
    assert_clean(&run);
}

#[test]
fn weights_late_joiner_gets_the_latest_and_the_event_wakes_a_waiter() {
    let run = run_id("weights");
    let ctx = IpcContext::new(&run).unwrap();
    let dims = model();
    let n = dims.total_len();
    let mut publisher = WeightsPublisher::new(&ctx, dims).unwrap();
    for v in 1..=3u64 {
        let w: Vec<f32> = (0..n).map(|i| (v * 1000 + i as u64) as f32).collect();
        assert_eq!(publisher.publish(v, &w).unwrap(), 0, "nobody subscribed yet");
    }
    // A late joiner: nothing before the learner's next connection update, then version 3 at once.
    let late = WeightsSubscriber::new(&ctx, dims).unwrap();
    assert!(publisher.update_connections().unwrap(), "the new subscriber is seen");
    assert!(late.wait_timeout(Duration::from_millis(500)).unwrap());
    let got = late.latest().unwrap().expect("history delivers the latest");
    assert_eq!(got.version(), 3);
    // The message carries the policy only: the learner's flat less the critic's tensors after it.
    assert_eq!(got.header().len as usize, dims.actor_len());
    assert_eq!(got.weights().len(), dims.actor_len());
    assert!(dims.actor_len() < n);
    assert_eq!(got.weights()[5], 3005.0);
    drop(got);
    assert!(late.latest().unwrap().is_none());

    // A waiter in another thread (own context: ports are not Send) is woken by the event.
    let run2 = run.clone();
    let (tx, rx) = std::sync::mpsc::channel();
    let waiter = std::thread::spawn(move || {
        let ctx = IpcContext::new(&run2).unwrap();
        let sub = WeightsSubscriber::new(&ctx, dims).unwrap();
        tx.send(()).unwrap();
        let start = Instant::now();
        let mut newest = 0;
        while newest < 5 {
            assert!(sub.wait_timeout(Duration::from_secs(10)).unwrap(), "not woken");
            if let Some(w) = sub.latest().unwrap() {
                newest = w.version();
            }
        }
        start.elapsed()
    });
    rx.recv().unwrap();
    publisher.update_connections().unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let w: Vec<f32> = vec![0.5; n];
    publisher.publish(4, &w).unwrap();
    publisher.publish(5, &w).unwrap();
    let waited = waiter.join().unwrap();
    assert!(waited >= Duration::from_millis(150), "it did wait: {waited:?}");
    assert!(waited < Duration::from_secs(5), "woken promptly: {waited:?}");
    // The first subscriber drains 4 and 5 and keeps only 5.
    assert_eq!(late.latest().unwrap().unwrap().version(), 5);

    // Wrong length is refused before anything is sent (the policy alone is a right one); wrong
    // dims at the receiver name the field.
    assert!(publisher.publish(6, &w[1..]).is_err());
    assert!(publisher.publish(6, &w[..dims.actor_len() + 1]).is_err());
    publisher.publish(6, &w[..dims.actor_len()]).unwrap();
    let other = WeightsSubscriber::new(&ctx, ModelDims { hidden: 9, ..dims }).unwrap();
    publisher.publish(6, &w).unwrap();
    match other.latest() {
        Err(IpcError::InvalidMessage { field: "dims.hidden", expected: 9, got: 8, .. }) => {}
        r => panic!("{r:?}"),
    }
    drop((publisher, late, other, ctx));
    assert_clean(&run);
}

/// An actor keeps the weights it acts with while newer ones arrive: draining to the newest must
/// not run into iceoryx2's borrow limit (a race once seen as an actor exiting on ExceedsMaxBorrows).
#[test]
fn latest_weights_while_holding_the_current_ones() {
    let run = run_id("hold");
    let ctx = IpcContext::new(&run).unwrap();
    let dims = model();
    let n = dims.total_len();
    let mut publisher = WeightsPublisher::new(&ctx, dims).unwrap();
    let sub = WeightsSubscriber::new(&ctx, dims).unwrap();
    publisher.update_connections().unwrap();
    publisher.publish(1, &vec![1.0; n]).unwrap();
    let mut current = sub.latest().unwrap().expect("version 1");
    for v in 2..=6u64 {
        publisher.publish(v, &vec![v as f32; n]).unwrap();
        publisher.publish(v * 100, &vec![0.0; n]).unwrap();
        // Two are waiting (buffer 2) while `current` is held.
        let next = sub.latest().unwrap().expect("newer weights");
        assert_eq!(next.version(), v * 100);
        current = next;
    }
    assert_eq!(current.version(), 600);
    drop(current);
    drop((sub, publisher, ctx));
    cleanup(&run).unwrap();
}

#[test]
fn two_runs_do_not_see_each_other() {
    let (a, b) = (run_id("iso-a"), run_id("iso-b"));
    let ca = IpcContext::new(&a).unwrap();
    let cb = IpcContext::new(&b).unwrap();
    // The same service name in both runs' configs: a sample sent in run a never reaches run b.
    let name: ServiceName = "sitecrew/shared/probe".try_into().unwrap();
    let sa = ca.node().service_builder(&name).publish_subscribe::<u64>().open_or_create().unwrap();
    let sb = cb.node().service_builder(&name).publish_subscribe::<u64>().open_or_create().unwrap();
    let pa = sa.publisher_builder().create().unwrap();
    let suba = sa.subscriber_builder().create().unwrap();
    let subb = sb.subscriber_builder().create().unwrap();
    assert_eq!(pa.send_copy(42).unwrap(), 1, "only run a's subscriber");
    assert_eq!(*suba.receive().unwrap().unwrap().payload(), 42);
    assert!(subb.receive().unwrap().is_none());
    // Full-stack: rollouts in run a reach nobody in run b.
    let rb = RolloutSubscriber::new(&cb, dims(), 2).unwrap();
    let mut ra = RolloutPublisher::new(&ca, dims(), 0, 0).unwrap();
    assert_eq!(ra.subscribers(), 0);
    assert_eq!(ra.loan().unwrap().send().unwrap(), 0);
    assert!(rb.receive().unwrap().is_none());
    // Each run lists only its own nodes.
    let count = |cfg| {
        let mut n = 0;
        Node::<ipc::Service>::list(cfg, |_| {
            n += 1;
            CallbackProgression::Continue
        })
        .unwrap();
        n
    };
    assert_eq!(count(ca.config()), 1);
    assert_eq!(count(cb.config()), 1);
    drop((pa, suba, subb, sa, sb, ra, rb, ca, cb));
    assert_clean(&a);
    assert_clean(&b);
}

#[test]
fn episodes_and_control_round_trip() {
    let run = run_id("stats");
    let ctx = IpcContext::new(&run).unwrap();
    let sub = EpisodeSubscriber::new(&ctx).unwrap();
    let publisher = EpisodePublisher::new(&ctx).unwrap();
    for env in 0..300u32 {
        let end_reason = if env % 2 == 1 { stats::END_DONE } else { stats::END_TIMEOUT };
        let mut s = EpisodeStat {
            actor_id: 2,
            env,
            n_robots: 3,
            n_terms: 8,
            success: env % 2,
            end_reason,
            ..Default::default()
        };
        s.set_robot_return(2, 7, env as f32);
        assert_eq!(publisher.send(&s).unwrap(), 1);
        if env % 100 == 99 {
            // Drain now and then: the 256-record buffer would otherwise make send wait.
            let mut got = Vec::new();
            sub.drain_into(&mut got).unwrap();
            assert_eq!(got.len(), 100);
            assert!(got.iter().enumerate().all(|(i, s)| s.env as usize == env as usize - 99 + i));
            assert_eq!(got[99].robot_return(2, 7), env as f32);
            assert_eq!(got[0].schema_version, SCHEMA_VERSION);
        }
    }

    let mut control = ControlPublisher::new(&ctx).unwrap();
    let actor = ControlSubscriber::new(&ctx).unwrap();
    assert!(!actor.wait_timeout(Duration::from_millis(20)).unwrap());
    control.send(Command::Pause, ALL).unwrap();
    control.send(Command::Resume, 5).unwrap();
    assert!(actor.wait_timeout(Duration::from_millis(500)).unwrap());
    assert_eq!(actor.latest_for(4).unwrap(), Some(Command::Pause), "Resume was for actor 5");
    control.send(Command::Stop, ALL).unwrap();
    // A late joiner learns the current state from history.
    let late = ControlSubscriber::new(&ctx).unwrap();
    control.update_connections().unwrap();
    assert_eq!(late.latest_for(4).unwrap(), Some(Command::Stop));
    drop((sub, publisher, control, actor, late, ctx));
    assert_clean(&run);
}

/// The learner's gather wait: one WaitSet, built once, over the rollouts', the control's and the
/// swap requests' events wakes at once for each, and not for nothing.
#[test]
fn one_wait_wakes_for_a_chunk_a_control_record_or_a_request() {
    let run = run_id("waitset");
    let ctx = IpcContext::new(&run).unwrap();
    let rollouts = RolloutSubscriber::new(&ctx, dims(), 2).unwrap();
    let control_sub = ControlSubscriber::new(&ctx).unwrap();
    let requests = RequestServer::new(&ctx, Channel::LearnerRequests).unwrap();
    {
        let waitset = sitecrew_ipc_schema::WaitSet::new().unwrap();
        let waiter = waitset.attach(&[rollouts.wake(), control_sub.wake(), requests.wake()]).unwrap();
        let ready = || Ok(rollouts.has_chunks()? || control_sub.has_records()? || requests.has_requests()?);
        let start = Instant::now();
        assert!(!waiter.wait_until(Duration::from_millis(60), ready).unwrap(), "nothing came");
        assert!(start.elapsed() >= Duration::from_millis(55), "{:?}", start.elapsed());
        let run2 = run.clone();
        let sender = std::thread::spawn(move || {
            let ctx = IpcContext::new(&run2).unwrap();
            let mut control = ControlPublisher::new(&ctx).unwrap();
            control.update_connections().unwrap();
            std::thread::sleep(Duration::from_millis(100));
            control.send(Command::Pause, ALL).unwrap();
            std::thread::sleep(Duration::from_millis(200));
            let mut client = RequestClient::new(&ctx, Channel::LearnerRequests).unwrap();
            let reply = client.call(&Request::new(RequestKind::Swap, 0, "x"), Duration::from_secs(10)).unwrap();
            assert!(reply.is_ok(), "{}", reply.text());
            let mut publisher = RolloutPublisher::new(&ctx, dims(), 3, 0).unwrap();
            publisher.wait_for_subscribers(1, Duration::from_secs(5)).unwrap();
            std::thread::sleep(Duration::from_millis(100));
            publisher.loan().unwrap().send().unwrap();
            std::thread::sleep(Duration::from_millis(300));
        });
        let start = Instant::now();
        assert!(waiter.wait_until(Duration::from_secs(10), ready).unwrap());
        assert!(start.elapsed() < Duration::from_secs(2), "woken by the control record: {:?}", start.elapsed());
        assert_eq!(control_sub.latest_for(1).unwrap(), Some(Command::Pause));
        let start = Instant::now();
        assert!(waiter.wait_until(Duration::from_secs(10), ready).unwrap());
        assert!(start.elapsed() < Duration::from_secs(2), "woken by the request: {:?}", start.elapsed());
        assert_eq!(requests.serve(|_, _| Reply::done(0, "ok")).unwrap(), 1);
        let start = Instant::now();
        // The wait for the chunk also takes the time the request's client needs to see its reply.
        assert!(waiter.wait_until(Duration::from_secs(10), ready).unwrap());
        assert!(start.elapsed() < Duration::from_secs(3), "woken by the chunk: {:?}", start.elapsed());
        assert_eq!(rollouts.receive().unwrap().expect("the chunk").header().actor_id, 3);
        sender.join().unwrap();
    }
    drop((rollouts, control_sub, requests, ctx));
    assert_clean(&run);
}

const ALL: u32 = sitecrew_ipc_schema::control::ALL_TARGETS;

/// Child half of `cleanup_after_a_killed_process`: opens every service, then waits to be killed.
#[test]
fn child_killed_actor() {
    if std::env::var(CHILD_ROLE).as_deref() != Ok("killed-actor") {
        return;
    }
    let run = std::env::var(CHILD_RUN).expect("run id");
    let ctx = IpcContext::new(&run).expect("context");
    let _r = RolloutPublisher::new(&ctx, dims(), 1, 0).expect("rollouts");
    let _w = WeightsSubscriber::new(&ctx, model()).expect("weights");
    let _e = EpisodePublisher::new(&ctx).expect("episodes");
    let _c = ControlSubscriber::new(&ctx).expect("control");
    println!("READY");
    std::thread::sleep(Duration::from_secs(30));
}

#[test]
fn cleanup_after_a_killed_process() {
    let run = run_id("killed");
    let mut child = Reap(Some(spawn_child("child_killed_actor", "killed-actor", &run)));
    let c = child.0.as_mut().unwrap();
    let mut out = BufReader::new(c.stdout.take().unwrap());
    let mut line = String::new();
    while !line.contains("READY") {
        line.clear();
        assert!(out.read_line(&mut line).unwrap() > 0, "child ended before READY");
    }
    assert!(!leftover_files(&run).unwrap().is_empty(), "a live run has files");
    c.kill().unwrap(); // SIGKILL: nothing of the child's cleans up
    c.wait().unwrap(); // reaped, so its file locks are gone
    child.0 = None;
    let before = leftover_files(&run).unwrap();
    assert!(!before.is_empty(), "a killed process leaves files");
    let report = cleanup(&run).unwrap();
    assert_eq!(report.dead_nodes_removed, 1, "{report:?}");
    let left = leftover_files(&run).unwrap();
    assert!(left.is_empty(), "left after cleanup: {left:?}; before: {before:?}");
}

#[test]
fn files_are_prefixed_and_cleanup_leaves_nothing() {
    let run = run_id("files");
    let ctx = IpcContext::new(&run).unwrap();
    let mut rp = RolloutPublisher::new(&ctx, dims(), 0, 0).unwrap();
    let rs = RolloutSubscriber::new(&ctx, dims(), 2).unwrap();
    let mut wp = WeightsPublisher::new(&ctx, model()).unwrap();
    let ws = WeightsSubscriber::new(&ctx, model()).unwrap();
    rp.loan().unwrap().send().unwrap();
    wp.publish(1, &vec![0.0; model().total_len()]).unwrap();
    let live = leftover_files(&run).unwrap();
    let shm = live.iter().filter(|p| p.starts_with("/dev/shm")).count();
    let root = live.iter().filter(|p| p.starts_with("/tmp/iceoryx2")).count();
    eprintln!("files of a live run ({shm} in /dev/shm, {root} under /tmp/iceoryx2):");
    for p in &live {
        eprintln!("  {}", p.display());
    }
    assert!(shm > 0 && root > 0, "{live:?}");
    drop((rs.receive(), ws.latest()));
    drop((rp, rs, wp, ws, ctx));
    let after_drop = leftover_files(&run).unwrap();
    eprintln!("after every port and node is dropped: {after_drop:?}");
    // iceoryx2 0.10 keeps exactly one per-prefix management segment after a clean exit.
    assert_eq!(after_drop.len(), 1, "{after_drop:?}");
    assert!(after_drop[0].starts_with("/dev/shm") && after_drop[0].to_string_lossy().ends_with("global_mgmt"));
    let report = cleanup(&run).unwrap();
    eprintln!("cleanup: {report:?}");
    assert!(leftover_files(&run).unwrap().is_empty());
    // Cleaning up a finished (or never started) run again is harmless.
    assert_eq!(cleanup(&run).unwrap(), CleanupReport::default());
}

#[test]
fn requests_get_one_reply_each_even_when_resent() {
    let run = run_id("req");
    {
        let server_ctx = IpcContext::new(&run).unwrap();
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let handled = std::sync::Arc::new(AtomicU32::new(0));
        let (stop2, handled2, run2) = (stop.clone(), handled.clone(), run.clone());
        let server = std::thread::spawn(move || {
            let _ctx = server_ctx;
            let ctx = IpcContext::new(&run2).unwrap();
            let server = RequestServer::new(&ctx, Channel::Requests).unwrap();
            while !stop2.load(Ordering::SeqCst) {
                let n = server
                    .serve(|kind, req| match kind {
                        RequestKind::Scale if req.value <= 8 => Reply::done(req.value, "scaled"),
                        RequestKind::Scale => Reply::refused("at most 8 actors"),
                        RequestKind::Swap => Reply::done(41, &req.text()),
                    })
                    .unwrap();
                handled2.fetch_add(n as u32, Ordering::SeqCst);
                std::thread::sleep(Duration::from_millis(1));
            }
        });
        let ctx = IpcContext::new(&run).unwrap();
        let mut client = RequestClient::new(&ctx, Channel::Requests).unwrap();
        let r = client.call(&Request::new(RequestKind::Scale, 3, ""), Duration::from_secs(5)).unwrap();
        assert!(r.is_ok() && r.value == 3, "{r:?}");
        let r = client.call(&Request::new(RequestKind::Scale, 30, ""), Duration::from_secs(5)).unwrap();
        assert!(!r.is_ok() && r.text().contains("at most 8"), "{}", r.text());
        let r = client.call(&Request::new(RequestKind::Swap, 0, "/x/y.safetensors"), Duration::from_secs(5)).unwrap();
        assert_eq!((r.value, r.text().as_str()), (41, "/x/y.safetensors"));
        // Each call was handled once, however often it was resent.
        assert_eq!(handled.load(Ordering::SeqCst), 3);
        stop.store(true, Ordering::SeqCst);
        server.join().unwrap();
        // Nobody serves another channel: the call times out with a clear error.
        let mut lonely = RequestClient::new(&ctx, Channel::LearnerRequests).unwrap();
        let e = lonely.call(&Request::new(RequestKind::Swap, 0, "a"), Duration::from_millis(300)).unwrap_err();
        assert!(e.to_string().contains("learner-requests"), "{e}");
    }
    assert_clean(&run);
}

#[test]
fn heartbeats_reach_the_orchestrator() {
    let run = run_id("hb");
    {
        let ctx = IpcContext::new(&run).unwrap();
        let sub = StatusSubscriber::new(&ctx).unwrap();
        let mut publisher = StatusPublisher::new(&ctx).unwrap();
        assert!(publisher.due());
        let beat = Heartbeat {
            role: status::ROLE_ACTOR,
            id: 3,
            incarnation: 2,
            pid: 77,
            policy_version: 9,
            ..Default::default()
        };
        publisher.send(&beat).unwrap();
        assert!(!publisher.due());
        publisher.send_if_due(|| panic!("not due yet")).unwrap();
        let mut got = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(2);
        while got.is_empty() && Instant::now() < deadline {
            sub.drain_into(&mut got).unwrap();
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(got.len(), 1);
        assert_eq!((got[0].id, got[0].incarnation, got[0].policy_version), (3, 2, 9));
        assert!(got[0].sent_unix_ns > 0 && got[0].schema_version == SCHEMA_VERSION);
    }
    assert_clean(&run);
}
