//! The step path allocates nothing: stepping environments (including collisions, episode ends and
//! auto-resets) performs no heap allocation in sitecrew's code once the buffers exist.
//!
//! Two allocations are outside our hands and are told apart by their call stack: rapier's world
//! step allocates inside its island solver (about 1–2 times per step, more when contacts start),
//! and starting a task's leg runs `pathfinding`'s A*, which owns its open list — so the robots
//! here never take a task.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use sitecrew_env::{Actions, Buffers, Scenario, VecEnv};

struct Auditing;

static ARMED: AtomicBool = AtomicBool::new(false);
static OURS: AtomicUsize = AtomicUsize::new(0);
static RAPIER: AtomicUsize = AtomicUsize::new(0);
static FIRST: Mutex<Option<String>> = Mutex::new(None);

thread_local! {
    static INSIDE: Cell<bool> = const { Cell::new(false) };
}

fn audit() {
    if !ARMED.load(Ordering::Relaxed) || INSIDE.with(Cell::get) {
        return;
    }
    INSIDE.with(|c| c.set(true));
    let trace = std::backtrace::Backtrace::force_capture().to_string();
    if trace.contains("rapier2d::") {
        RAPIER.fetch_add(1, Ordering::Relaxed);
    } else {
        OURS.fetch_add(1, Ordering::Relaxed);
        FIRST.lock().unwrap().get_or_insert(trace);
    }
    INSIDE.with(|c| c.set(false));
}

unsafe impl GlobalAlloc for Auditing {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        audit();
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        audit();
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Auditing = Auditing;

#[test]
fn stepping_allocates_nothing_outside_rapier() {
    for name in ["default", "site-large", "vmas-equal"] {
        let mut scenario = Scenario::embedded(name).unwrap();
        // Short episodes, so truncation resets happen too where collisions only penalize.
        scenario.max_duration_s = 30.0;
        let mut env = VecEnv::new(scenario, 8, 7).unwrap();
        let d = env.dims();
        let mut buf = Buffers::new(&d);
        let wait = vec![(d.choices - 1) as u32; d.agents()];
        // Full speed with a slight turn: robots hit walls and each other, episodes end and reset.
        let drive: Vec<f32> = (0..d.agents()).flat_map(|a| [1.0, if a % 2 == 0 { 0.3 } else { -0.2 }]).collect();
        env.reset(&mut buf.out()).unwrap();
        // Warm-up: scratch vectors reach their working capacity.
        for _ in 0..100 {
            env.step(Actions { choice: &wait, drive: &drive }, &mut buf.out()).unwrap();
        }
        let mut ended = 0;
        OURS.store(0, Ordering::Relaxed);
        ARMED.store(true, Ordering::Relaxed);
        for _ in 0..400 {
            env.step(Actions { choice: &wait, drive: &drive }, &mut buf.out()).unwrap();
            ended += env.finished().len();
        }
        ARMED.store(false, Ordering::Relaxed);
        assert!(ended > 0, "{name}: no episode ended, so resets were not exercised");
        let ours = OURS.load(Ordering::Relaxed);
        assert_eq!(ours, 0, "{name}: {ours} allocations outside rapier; the first:\n{:?}", FIRST.lock().unwrap());
    }
    assert!(RAPIER.load(Ordering::Relaxed) > 0, "the audit saw rapier's own allocations, so it is armed");
}
