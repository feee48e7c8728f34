//! The simulated VLA: `p` from each item's progress and the configured model of it, chunks
//! towards the item, ground truth in `reply.sim`.

use std::time::Duration;

use rand::Rng;

use crate::exec::{Clock, Observation, Reply, Vla, VlaError};

use super::world::*;

/// The simulated VLA.
#[derive(Clone)]
pub struct SimVla {
    pub(super) world: World,
    pub(super) open_loop: Option<u32>,
}

impl SimVla {
    pub fn new(world: World) -> Self {
        SimVla {
            world,
            open_loop: None,
        }
    }

    /// For a robot that is not the simulated one: the VLA cannot see the robot's progress, so it
    /// assumes `steps` actions were executed between two of its inferences about an item.
    pub fn open_loop(mut self, steps: u32) -> Self {
        self.open_loop = Some(steps);
        self
    }
}

impl Vla for SimVla {
    async fn infer(&mut self, _obs: &Observation, prompt: &str) -> Result<Reply, VlaError> {
        // The model answers about the scene as it is now, when the observation was taken; the
        // answer arrives `inference_ms` later, whatever the robot does meanwhile.
        let (reply, clock, deadline) = {
            let mut guard = self.world.lock();
            let w = &mut *guard;
            let deadline = w.clock.now() + Duration::from_secs_f64(w.cfg.inference_ms / 1000.0);
            (self.answer(w, prompt), w.clock.clone(), deadline)
        };
        clock.until(deadline).await;
        reply
    }

    fn another(&self) -> Option<Self> {
        Some(self.clone())
    }
}

impl SimVla {
    pub(super) fn answer(&self, w: &mut WorldState, prompt: &str) -> Result<Reply, VlaError> {
        let fault = w.rng.random_bool(w.cfg.fault_rate.clamp(0.0, 1.0));
        let previous = w.active.clone();
        let i = w.select(prompt);
        if let (Some(steps), Some(i)) = (self.open_loop, i) {
            if previous[w.items[i].lane] == Some(i) {
                w.progress(i, steps);
            }
        }
        let p = w.p_for(i);
        if fault {
            return Err(VlaError::new(
                "no_reply",
                "the simulated VLA did not answer",
            ));
        }
        let actions = w.chunk(i);
        let features = w.cfg.features.then(|| w.features(i));
        let (truth, outputs) = match i {
            Some(i) if !w.items[i].outputs.is_empty() => w.outputs(i),
            _ => Default::default(),
        };
        let mut extra = serde_json::Map::new();
        if let Some(i) = i {
            let item = &w.items[i];
            let mut sim = serde_json::json!({
                "stage": item.stage,
                "progress": round6(item.progress()),
                "done": item.done,
            });
            if !truth.is_empty() {
                sim["outputs"] = serde_json::json!(truth);
            }
            extra.insert("sim".into(), sim);
        }
        Ok(Reply {
            actions,
            p: Some(round6(p)),
            features,
            outputs,
            extra,
        })
    }
}
