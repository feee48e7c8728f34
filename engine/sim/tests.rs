//! The simulator's unit tests: its determinism, its replies and its ground truth.

use std::time::Duration;

use super::*;
use crate::compile::compile;
use crate::exec::{Clock, Reply, Robot, Vla};
use crate::spec::load_path;

fn candy() -> TaskGraph {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tasks/candy.yaml");
    compile(&load_path(path.as_ref()).unwrap().task).unwrap()
}

fn block<F: std::future::Future>(f: F) -> F::Output {
    tokio::runtime::Builder::new_current_thread()
        .build()
        .unwrap()
        .block_on(f)
}

fn block_timed<F: std::future::Future>(f: F) -> F::Output {
    tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .build()
        .unwrap()
        .block_on(f)
}

#[test]
fn pace_reads_realtime_virtual_and_speed_ups() {
    assert_eq!("realtime".parse(), Ok(Pace::Speed(1.0)));
    assert_eq!("virtual".parse(), Ok(Pace::Virtual));
    assert_eq!("12.5x".parse(), Ok(Pace::Speed(12.5)));
    for text in ["realtime", "virtual", "12.5x", "20x"] {
        assert_eq!(text.parse::<Pace>().unwrap().to_string(), text);
    }
    for bad in ["", "x", "0x", "-2x", "fast", "10", "infx", "NaNx"] {
        assert!(bad.parse::<Pace>().is_err(), "{bad}");
    }
}

#[test]
fn a_paced_robot_takes_its_control_period_per_action_on_the_wall_clock() {
    let g = candy();
    let origin = tokio::time::Instant::now();
    // 25 actions at 50 Hz are 0.5 s on a robot: 50 ms at 10x; homing 1.5 s: 150 ms.
    let mut sim = Sim::with_clock(
        &g,
        SimConfig::default(),
        None,
        SimClock::paced(origin, 10.0),
    );
    let obs = block_timed(sim.robot.observe()).unwrap();
    let r = block_timed(sim.vla.infer(&obs, "Pick up the gummies")).unwrap();
    let infer = origin.elapsed();
    assert!(infer >= Duration::from_micros(8_600), "{infer:?}");
    let before = (
        tokio::time::Instant::now(),
        sim.world.lock().items[0].steps_done,
    );
    block_timed(sim.robot.execute(r.actions.first(25), 14)).unwrap();
    let took = before.0.elapsed();
    assert!(took >= Duration::from_millis(50), "{took:?}");
    assert_eq!(sim.world.lock().items[0].steps_done, before.1 + 25);
    // Its clock is the wall clock since the origin, as the executor's is.
    let now = sim.clock.now();
    assert!(now >= infer + took, "{now:?}");
    let start = tokio::time::Instant::now();
    block_timed(sim.robot.home(&g.robot.home)).unwrap();
    assert!(start.elapsed() >= Duration::from_millis(150));
    // A virtual robot takes no wall time and moves its clock instead.
    let mut sim = Sim::new(&g, SimConfig::default(), None);
    let start = std::time::Instant::now();
    block(sim.robot.execute(r.actions.first(25), 14)).unwrap();
    assert_eq!(sim.clock.now(), Duration::from_millis(500));
    assert!(start.elapsed() < Duration::from_millis(500));
}

#[test]
fn observations_are_shaped_like_aloha() {
    let g = candy();
    for (layout, shape) in [
        (ImageLayout::Chw, vec![3, 48, 64]),
        (ImageLayout::Hwc, vec![48, 64, 3]),
    ] {
        let cfg = SimConfig {
            image_height: 48,
            image_width: 64,
            image_layout: layout,
            ..SimConfig::default()
        };
        let mut sim = Sim::new(&g, cfg, None);
        let obs = block(sim.robot.observe()).unwrap();
        assert_eq!(obs.state.len(), 14);
        let names: Vec<&str> = obs.images.iter().map(|i| i.name.as_str()).collect();
        assert_eq!(names, CAMERAS);
        for img in &obs.images {
            assert_eq!(img.shape, shape);
            assert_eq!(img.data.len(), 3 * 48 * 64);
        }
    }
}

#[test]
fn p_falls_only_once_the_work_is_done_and_time_is_virtual() {
    let g = candy();
    let mut sim = Sim::new(&g, SimConfig::default(), None);
    let obs = block(sim.robot.observe()).unwrap();
    let mut ps = Vec::new();
    loop {
        let r = block(sim.vla.infer(&obs, "Pick up the gummies")).unwrap();
        let done = r.extra["sim"]["done"].as_bool().unwrap();
        ps.push((r.p.unwrap(), done));
        if done {
            break;
        }
        assert_eq!((r.actions.horizon, r.actions.dof), (50, 14));
        block(sim.robot.execute(r.actions.first(25), 14)).unwrap();
    }
    assert!(ps[..ps.len() - 1].iter().all(|&(p, _)| p > 0.2), "{ps:?}");
    assert!(ps.last().unwrap().0 < 0.2);
    // 86 ms per inference and 20 ms per action, nothing else.
    let n = ps.len() as u64;
    assert_eq!(
        sim.clock.now(),
        Duration::from_millis(86 * n + 25 * 20 * (n - 1))
    );
    assert_eq!(sim.world.truth().packed, ["gummies"]);
}

#[test]
fn a_repeated_prompt_moves_to_the_next_item_only_after_home() {
    let g = candy();
    let mut sim = Sim::new(&g, SimConfig::default(), None);
    let obs = block(sim.robot.observe()).unwrap();
    let stage_of = |r: &Reply| r.extra["sim"]["stage"].as_str().unwrap().to_owned();
    let mut r = block(sim.vla.infer(&obs, "Pick up the kinder")).unwrap();
    assert_eq!(stage_of(&r), "kinder#1");
    while !r.extra["sim"]["done"].as_bool().unwrap() {
        block(sim.robot.execute(r.actions.first(50), 14)).unwrap();
        r = block(sim.vla.infer(&obs, "Pick up the kinder")).unwrap();
    }
    // Still about the first bar (now done) until the robot has been home.
    let again = block(sim.vla.infer(&obs, "Pick up the kinder")).unwrap();
    assert_eq!(stage_of(&again), "kinder#1");
    block(sim.robot.home(&g.robot.home)).unwrap();
    let next = block(sim.vla.infer(&obs, "Pick up the kinder")).unwrap();
    assert_eq!(stage_of(&next), "kinder#2");
}

#[test]
fn stall_specs_parse() {
    let s: Stall = "kinder#2:1".parse().unwrap();
    assert_eq!((s.stage.as_str(), s.attempts), ("kinder#2", Some(1)));
    let s: Stall = "gummies".parse().unwrap();
    assert_eq!(s.attempts, None);
    assert!("kinder:x".parse::<Stall>().is_err());
}
