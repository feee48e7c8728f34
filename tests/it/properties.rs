//! Property tests (proptest, fixed seed so runs are repeatable): task files, wire messages and
//! executor runs drawn at random never panic and keep their invariants.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use bytes::Bytes;
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};
use seqrun::compile::compile;
use seqrun::exec::{
    Actions, Clock, Executor, Observation, Reply, Robot, RobotError, RunInfo, Vla, VlaError,
};
use seqrun::spec::load_bytes;
use seqrun::trace::{Event, Memory, Tracer};
use seqrun::transport::wire;

fn config(cases: u32) -> Config {
    Config {
        cases,
        rng_seed: RngSeed::Fixed(20261213),
        failure_persistence: None,
        ..Config::default()
    }
}

const CANDY: &str = include_str!("../../tasks/candy.yaml");

/// Pieces of task-file syntax to splice in: plausible keys, values and YAML punctuation.
fn fragment() -> impl Strategy<Value = String> {
    prop_oneof![
        Just("threshold: 1.5".to_owned()),
        Just("repeat: 0".to_owned()),
        Just("arm: middle".to_owned()),
        Just("- {id: x, prompt: X, arm: left}".to_owned()),
        Just("&a [*a]".to_owned()),
        Just("on_timeout: {retry: 2, then: skip}".to_owned()),
        Just("faults: {on_limit: hold}".to_owned()),
        Just("max_step: -1".to_owned()),
        "[a-z_]{1,12}: [0-9.]{1,4}",
        "[\\[\\]{}:,&*!|>'\"%@` \n\t-]{1,8}",
        any::<String>(),
    ]
}

/// Task files: valid ones, mutated ones, and plain noise.
fn task_file() -> impl Strategy<Value = Vec<u8>> {
    let base = CANDY.as_bytes().to_vec();
    let len = base.len();
    prop_oneof![
        proptest::collection::vec(any::<u8>(), 0..600),
        (0..len, fragment()).prop_map(move |(at, f)| {
            let mut b = CANDY.as_bytes().to_vec();
            let at = (0..=at)
                .rev()
                .find(|&i| CANDY.is_char_boundary(i))
                .unwrap_or(0);
            b.splice(at..at, f.into_bytes());
            b
        }),
        (0..len, 0..len).prop_map(|(a, b)| {
            let (a, b) = (a.min(b), a.max(b));
            let mut v = CANDY.as_bytes().to_vec();
            v.drain(a..b);
            v
        }),
        proptest::collection::vec((0..len, any::<u8>()), 1..8).prop_map(|flips| {
            let mut v = CANDY.as_bytes().to_vec();
            for (i, b) in flips {
                v[i] = b;
            }
            v
        }),
    ]
}

proptest! {
    #![proptest_config(config(512))]

    #[test]
    fn task_files_give_a_graph_or_located_errors(bytes in task_file()) {
        match load_bytes("p.yaml", &bytes) {
            Ok(t) => {
                // Whatever the checks let through compiles.
                prop_assert!(compile(&t.task).is_ok());
            }
            Err(errs) => {
                prop_assert!(!errs.diagnostics.is_empty());
                for d in &errs.diagnostics {
                    prop_assert!(d.span.start <= d.span.end && d.span.end <= errs.text.len());
                    let (l, c) = errs.line_col(d.span.start);
                    prop_assert!(l >= 1 && c >= 1);
                }
            }
        }
    }
}

fn messages() -> Vec<Vec<u8>> {
    std::fs::read_dir("tests/wire")
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "msgpack"))
        .map(|p| std::fs::read(p).unwrap())
        .collect()
}

proptest! {
    #![proptest_config(config(1024))]

    #[test]
    fn the_wire_decoder_never_panics(
        noise in proptest::collection::vec(any::<u8>(), 0..256),
        pick in any::<prop::sample::Index>(),
        flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..6),
        cut in any::<prop::sample::Index>(),
    ) {
        let samples = messages();
        let mut m = samples[pick.index(samples.len())].clone();
        for (i, b) in flips {
            let i = i.index(m.len());
            m[i] = b;
        }
        m.truncate(cut.index(m.len() + 1));
        for bytes in [Bytes::from(noise), Bytes::from(m)] {
            let _ = wire::decode_reply(&bytes, 14);
            let _ = wire::decode_observation(&bytes);
            let _ = wire::decode_execute(&bytes);
            let _ = wire::decode_home(&bytes);
            let _ = wire::decode_ack(&bytes);
            let _ = wire::decode_error(&bytes);
        }
    }
}

/// One step of a random VLA.
#[derive(Debug, Clone)]
enum Step {
    Answer(f64),
    Fault,
    NotFinite,
    BadP,
    WrongShape,
}

fn step() -> impl Strategy<Value = Step> {
    prop_oneof![
        6 => (0.0..1.0f64).prop_map(Step::Answer),
        1 => Just(Step::Fault),
        1 => Just(Step::NotFinite),
        1 => Just(Step::BadP),
        1 => Just(Step::WrongShape),
    ]
}

#[derive(Clone, Default)]
struct VClock(Arc<AtomicU64>);

impl Clock for VClock {
    fn now(&self) -> Duration {
        Duration::from_nanos(self.0.load(Ordering::Relaxed))
    }
    async fn sleep(&self, d: Duration) {
        self.0.fetch_add(d.as_nanos() as u64, Ordering::Relaxed);
    }
}

/// Answers from the steps; each valid chunk carries its step number as its value.
struct RandomVla {
    steps: VecDeque<Step>,
    served: u32,
    clock: VClock,
}

impl Vla for RandomVla {
    async fn infer(&mut self, _: &Observation, _: &str) -> Result<Reply, VlaError> {
        self.clock.0.fetch_add(50_000_000, Ordering::Relaxed);
        self.served += 1;
        let marker = self.served as f32 / 1000.0;
        let reply = |p: f64, v: f32, dof: usize| Reply {
            actions: Actions {
                horizon: 4,
                dof,
                data: vec![v; 4 * dof],
            },
            p: Some(p),
            features: None,
            outputs: Default::default(),
            extra: Default::default(),
        };
        // When the steps run out the VLA reports done, so every run ends.
        match self.steps.pop_front().unwrap_or(Step::Answer(0.0)) {
            Step::Answer(p) => Ok(reply(p, marker, 2)),
            Step::Fault => Err(VlaError::new("no_reply", "random")),
            Step::NotFinite => Ok(reply(0.9, f32::NAN, 2)),
            Step::BadP => Ok(reply(1.5, marker, 2)),
            Step::WrongShape => Ok(reply(0.9, marker, 3)),
        }
    }
}

struct Recorder {
    executed: Arc<Mutex<Vec<f32>>>,
    clock: VClock,
}

impl Robot for Recorder {
    async fn observe(&mut self) -> Result<Observation, RobotError> {
        Ok(Observation {
            state: vec![0.0; 2],
            images: vec![],
        })
    }
    async fn execute(&mut self, actions: &[f32], _: usize) -> Result<(), RobotError> {
        self.clock.0.fetch_add(40_000_000, Ordering::Relaxed);
        self.executed.lock().unwrap().push(actions[0]);
        Ok(())
    }
    async fn stop(&mut self) -> Result<(), RobotError> {
        Ok(())
    }
    async fn home(&mut self, _: &[f32]) -> Result<(), RobotError> {
        Ok(())
    }
}

const TASK: &str = "task: t
defaults: {timeout_s: 3, actions_per_chunk: 2, faults: {max_consecutive: 2, backoff_s: 0.05}}
robot:
  dof: 2
  arms:
    left: {joints: [0], limits: [[-10, 10]]}
    right: {joints: [1], limits: [[-10, 10]]}
  home: [0, 0]
subtasks:
  - {id: a, prompt: A, arm: both, on_failure: {retry: 1, then: skip}}
  - {id: b, prompt: B, arm: both, repeat: 2, on_timeout: skip, debounce: 2}
";

proptest! {
    #![proptest_config(config(256))]

    #[test]
    fn random_vla_runs_always_finish_and_never_execute_a_faulty_chunk(
        steps in proptest::collection::vec(step(), 0..120),
    ) {
        let task = load_bytes("t.yaml", TASK.as_bytes()).unwrap();
        let graph = compile(&task.task).unwrap();
        let clock = VClock::default();
        let vla = RandomVla { steps: steps.clone().into(), served: 0, clock: clock.clone() };
        let executed = Arc::new(Mutex::new(Vec::new()));
        let robot = Recorder { executed: executed.clone(), clock: clock.clone() };
        let memory = Memory::default();
        let mut ex = Executor::new(&graph, vla, robot, clock, Tracer::new().with(memory.clone()));
        let rt = tokio::runtime::Builder::new_current_thread().build().unwrap();
        let result = rt.block_on(ex.run(RunInfo::default()));
        prop_assert!(result.is_ok());
        let events = memory.events();
        prop_assert!(matches!(events.last(), Some(Event::RunFinished { .. })), "no run_finished");
        // Every executed chunk came from a well-formed answer with p at or above the threshold.
        for v in executed.lock().unwrap().iter() {
            let i = (v * 1000.0).round() as usize - 1;
            match steps.get(i) {
                Some(Step::Answer(p)) => prop_assert!(*p >= 0.2, "executed a chunk with p = {p}"),
                None => prop_assert!(false, "executed a chunk with p = 0 (the steps ran out)"),
                Some(other) => prop_assert!(false, "executed a chunk that came with {other:?}"),
            }
        }
    }
}
