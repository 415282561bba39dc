mod common;
use common::*;

const BASE: &str = r#"
name = "test"
dt = 0.2
max_duration_s = 20.0
[site]
width = 8.0
height = 6.0
material_area = [0.5, 0.5, 0.8, 0.8]
execution_area = [4.0, 1.0, 4.5, 2.0]
monitor_area = [6.0, 4.5, 6.3, 4.8]
[robot]
start_jitter = 0.0
[[robots]]
role = "bricklayer"
start = [2.0, 3.0]
heading_deg = 0.0
[[robots]]
role = "deliveryman"
start = [3.0, 3.0]
heading_deg = 180.0
[[robots]]
role = "inspector"
start = [1.0, 5.0]
heading_deg = 180.0
[schedule]
bricks = 1
[collision]
on_collision = "penalize"
"#;

#[test]
fn explore() {
    let mut s = Sim::new(parse(BASE), 1);
    let w = s.wait();
    println!("sched {:?}", s.env.schedule(0));
    for k in 0..30 {
        s.step(&[(w, [1.0, 0.0]), (w, [1.0, 0.0]), (w, [1.0, 0.0])]);
        let a = s.env.robot(0, 0);
        let b = s.env.robot(0, 1);
        let c = s.env.robot(0, 2);
        println!("{k} a {:?} {} b {:?} {} c {:?} coll {} {} {} tr {}", a.pos, a.heading, b.pos, b.heading, c.pos, s.term(0, "collision"), s.term(1, "collision"), s.term(2, "collision"), s.buf.truncated[0]);
    }
}
