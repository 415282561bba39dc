//! `--resume` at the process level, over real iceoryx2 shared memory: the learner runs (in a
//! thread of this test) while the test plays one actor, sending rollout chunks tagged with the
//! version it last received. Two updates, stop; then a learner resumed from the checkpoint must
//! publish the checkpoint's version first, continue the version sequence, the sample and chunk
//! counters and the actor's sequence numbers, append to metrics.jsonl, drop a chunk acted by a
//! version it has not reached, and count a re-sent chunk as a duplicate instead of using it.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use sitecrew_ipc_schema::control::LEARNER;
use sitecrew_ipc_schema::{
    Command, ControlPublisher, IpcContext, ModelDims, RolloutDims, RolloutPublisher, WeightsSubscriber,
};
use sitecrew_learner::args::LearnerArgs;
use sitecrew_learner::checkpoint;
use sitecrew_learner::process;

const DIMS: ModelDims = ModelDims { obs: 5, state: 6, hidden: 8, choices: 3, drive: 2 };
const ROLLOUT: RolloutDims =
    RolloutDims { steps: 4, envs: 2, robots: 2, obs: 5, state: 4, choices: 3, drive: 2, terms: 8 };

fn args(run: &str, dir: &Path, resume: Option<PathBuf>) -> LearnerArgs {
    LearnerArgs {
        run: run.into(),
        run_dir: dir.to_path_buf(),
        ppo_config: None,
        samples_per_update: 32, // two chunks of 4 steps × 2 envs × 2 robots
        checkpoint_every: 2,
        seed: 5,
        buffer: 2,
        obs: DIMS.obs,
        state: DIMS.state,
        hidden: DIMS.hidden,
        choices: DIMS.choices,
        drive: DIMS.drive,
        steps: ROLLOUT.steps,
        envs: ROLLOUT.envs,
        robots: ROLLOUT.robots,
        terms: ROLLOUT.terms,
        term_names: Vec::new(),
        roles: Vec::new(),
        resume,
        min_version: 0,
        sink: false,
        publish_every_ms: None,
        anneal_until_unix_ms: None,
        anneal_until_update: None,
        anneal_until_samples: None,
        device: sitecrew_learner::device::DeviceChoice::Cpu,
    }
}

/// One chunk of plausible data, every step tagged `version`; `seq` overrides its sequence number.
fn send(p: &mut RolloutPublisher, version: u64, seq: Option<u64>) {
    let mut c = p.loan().unwrap();
    if let Some(s) = seq {
        c.header_mut().seq = s;
    }
    let a = c.arrays_mut();
    for (i, x) in a.obs.iter_mut().chain(a.state.iter_mut()).chain(a.next_state.iter_mut()).enumerate() {
        *x = ((i * 7919) % 200) as f32 / 100.0 - 1.0;
    }
    a.mask.fill(1.0);
    for (i, ch) in a.choice.iter_mut().enumerate() {
        *ch = (i % 3) as f32;
    }
    a.drive.fill(0.25);
    a.logp.fill(-2.0);
    for (i, r) in a.reward.iter_mut().enumerate() {
        *r = (i % 5) as f32 * 0.1;
    }
    a.policy_version.fill(version as f32);
    c.send().unwrap();
}

/// The weights versions the test (as an actor) has seen.
struct Follow {
    sub: WeightsSubscriber,
    first: Option<u64>,
    current: Option<u64>,
}

impl Follow {
    fn new(ctx: &IpcContext) -> Self {
        Self { sub: WeightsSubscriber::new(ctx, DIMS).unwrap(), first: None, current: None }
    }

    /// Waits until the newest weights carry `version`.
    fn wait(&mut self, version: u64) {
        let deadline = Instant::now() + Duration::from_secs(20);
        while self.current != Some(version) {
            if let Some(s) = self.sub.latest().unwrap() {
                self.first.get_or_insert(s.version());
                self.current = Some(s.version());
                continue;
            }
            assert!(Instant::now() < deadline, "weights version {version} never came (have {:?})", self.current);
            let _ = self.sub.wait_timeout(Duration::from_millis(20));
        }
    }
}

fn update_lines(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .collect()
}

#[test]
fn a_resumed_learner_continues_versions_counters_and_sequences() {
    let run = format!("resume-{}", std::process::id());
    let dir = std::env::temp_dir().join(format!("sitecrew-process-resume-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    {
        let ctx = IpcContext::new(&run).unwrap();
        let mut control = ControlPublisher::new(&ctx).unwrap();
        let mut actor = RolloutPublisher::new(&ctx, ROLLOUT, 0, 0).unwrap();

        // Life 1: two updates, a checkpoint at version 2, stop.
        let a = args(&run, &dir, None);
        let learner = std::thread::spawn(move || process::run(&a));
        {
            let mut weights = Follow::new(&ctx);
            weights.wait(0);
            actor.wait_for_subscribers(1, Duration::from_secs(20)).unwrap();
            for v in 0..2 {
                weights.wait(v);
                send(&mut actor, v, None);
                send(&mut actor, v, None);
            }
            weights.wait(2);
        }
        control.send(Command::Stop, LEARNER).unwrap();
        learner.join().unwrap().unwrap();
        let meta = checkpoint::read_meta(&dir.join(checkpoint::LATEST)).unwrap();
        assert_eq!((meta.policy_version, meta.counters.updates, meta.counters.samples), (2, 2, 64));
        assert_eq!((meta.counters.chunks.received, meta.counters.chunks.used), (4, 4));
        assert_eq!(meta.counters.seqs, vec![checkpoint::SeqEntry { actor: 0, incarnation: 0, next: 4 }]);

        // Arguments that do not fit the checkpoint are refused before anything is opened.
        let mut bad = args(&run, &dir, Some(dir.join(checkpoint::LATEST)));
        bad.obs = 6;
        let msg = process::run(&bad).unwrap_err().to_string();
        assert!(msg.contains("obs: 5 in the checkpoint, 6 wanted"), "{msg}");
        let toml = dir.join("other.toml");
        std::fs::write(&toml, "lr = 0.1\n").unwrap();
        let mut bad = args(&run, &dir, Some(dir.join(checkpoint::LATEST)));
        bad.ppo_config = Some(toml);
        let msg = process::run(&bad).unwrap_err().to_string();
        assert!(msg.contains("`lr`") && msg.contains("exact resume"), "{msg}");

        // Life 2, from the checkpoint (the stop of life 1 is replaced first: control keeps the
        // latest command for late joiners).
        control.send(Command::Resume, LEARNER).unwrap();
        let a = args(&run, &dir, Some(dir.join(checkpoint::LATEST)));
        let learner = std::thread::spawn(move || process::run(&a));
        {
            let mut weights = Follow::new(&ctx);
            weights.wait(2);
            assert_eq!(weights.first, Some(2), "the resumed learner must publish the checkpoint's version first");
            actor.wait_for_subscribers(1, Duration::from_secs(20)).unwrap();
            // Acted by weights this learner never published (a previous life's): dropped.
            send(&mut actor, 99, None);
            for v in 2..4 {
                weights.wait(v);
                send(&mut actor, v, None);
                send(&mut actor, v, None);
            }
            weights.wait(4);
            // A chunk of life 1 sent again: a duplicate of the restored sequence, not used.
            send(&mut actor, 3, Some(1));
        }
        control.send(Command::Stop, LEARNER).unwrap();
        learner.join().unwrap().unwrap();
    }

    let meta = checkpoint::read_meta(&dir.join(checkpoint::LATEST)).unwrap();
    let c = meta.counters.chunks;
    assert_eq!((meta.policy_version, meta.counters.updates, meta.counters.samples), (4, 4, 128));
    assert_eq!((c.received, c.used, c.ahead, c.duplicates, c.missing, c.dropped_lag), (9, 8, 1, 1, 0, 0), "{c:?}");
    assert_eq!(c.used + c.ahead + c.dropped_lag + c.unused_at_stop, c.received, "{c:?}");
    assert_eq!(meta.counters.seqs, vec![checkpoint::SeqEntry { actor: 0, incarnation: 0, next: 9 }]);
    let versions: Vec<u64> = checkpoint::list_in(&dir).unwrap().into_iter().map(|(v, _)| v).collect();
    assert_eq!(versions, vec![2, 4]);
    // metrics.jsonl: both lives, appended, the update numbers continuing.
    let lines = update_lines(&dir);
    let updates: Vec<u64> = lines.iter().filter_map(|l| l["update"].as_u64()).collect();
    assert_eq!(updates, vec![1, 2, 3, 4]);
    assert_eq!(lines.iter().filter(|l| l["final"] == true).count(), 2);
    let last = lines.iter().rev().find(|l| l["update"].is_u64()).unwrap();
    assert_eq!(last["samples"], 128);

    sitecrew_ipc_schema::cleanup(&run).unwrap();
    assert!(sitecrew_ipc_schema::leftover_files(&run).unwrap().is_empty());
    std::fs::remove_dir_all(dir).ok();
}
