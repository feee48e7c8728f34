//! Safety on every action before it reaches the robot.
//!
//! Three rules, applied row by row to the part of a chunk that will be executed:
//!
//! 1. an arm the stage does not own holds its current position (unless the stage's arm is
//!    `both`), whatever the VLA sent for it;
//! 2. every owned joint is clamped to its arm's limits;
//! 3. no joint moves more than `max_step` from one step to the next (LeRobot's
//!    `max_relative_target`), the first step measured from the observed state.
//!
//! Each change is counted, so the trace says how often and by how much the VLA was overruled.
//! In a branch of a parallel region rule 1 still applies to the chunk but is not counted: the
//! other dimensions belong to the other branches, and the merger takes them from there.

use crate::compile::{RobotModel, Stage};

pub use crate::trace::Interventions;

/// The rules for one stage.
#[derive(Debug, Clone)]
pub struct Guardrails {
    owned: Vec<bool>,
    /// Per dimension: `[lower, upper]`, infinite where there is no limit.
    limits: Vec<[f32; 2]>,
    /// Per dimension, infinite where there is no limit.
    max_step: Vec<f32>,
    /// Whether holding a dimension the stage does not own is an intervention: not in a branch
    /// of a parallel region, where the other dimensions are the other branches' and the merger
    /// fills them in whatever the VLA sent.
    count_held: bool,
    /// The dimensions held, and the owned ones with `[lower, upper]` and step limit.
    held_dims: Vec<usize>,
    owned_dims: Vec<(usize, f32, f32, f32)>,
}

impl Guardrails {
    pub fn new(robot: &RobotModel, stage: &Stage) -> Self {
        let mut owned = vec![false; robot.dof];
        for &d in &stage.dims {
            owned[d] = true;
        }
        let mut limits = vec![None; robot.dof];
        let mut max_step = vec![None; robot.dof];
        for arm in &robot.arms {
            for (&j, &l) in arm.joints.iter().zip(&arm.limits) {
                limits[j] = Some(l);
                max_step[j] = arm.max_step;
            }
        }
        // Dimensions no arm owns (rare) are not held: nothing says what they control.
        for (d, o) in owned.iter_mut().enumerate() {
            if limits[d].is_none() {
                *o = true;
            }
        }
        Guardrails {
            owned,
            limits: limits
                .iter()
                .map(|l| l.unwrap_or([f32::NEG_INFINITY, f32::INFINITY]))
                .collect(),
            max_step: max_step
                .iter()
                .map(|m| m.unwrap_or(f32::INFINITY))
                .collect(),
            count_held: stage.branch.is_none(),
            held_dims: Vec::new(),
            owned_dims: Vec::new(),
        }
        .indexed()
    }

    fn indexed(mut self) -> Self {
        for d in 0..self.owned.len() {
            if self.owned[d] {
                let [lo, hi] = self.limits[d];
                self.owned_dims.push((d, lo, hi, self.max_step[d]));
            } else {
                self.held_dims.push(d);
            }
        }
        self
    }

    /// Applies the rules in place to `rows` (row-major, `current.len()` values per row);
    /// `current` is the robot's state when the chunk was requested.
    pub fn apply(&self, current: &[f32], rows: &mut [f32]) -> Interventions {
        let dof = current.len();
        let mut out = Interventions::default();
        // Dimensions in ascending order: a row narrower than the robot (never sent: replies are
        // checked for `[H, dof]` first) is checked as far as it goes.
        let held_dims = || self.held_dims.iter().take_while(move |&&d| d < dof);
        let owned_dims = || self.owned_dims.iter().take_while(move |o| o.0 < dof);
        // The step limit needs the previous row's value, kept only where there is one.
        let stepped = owned_dims().any(|o| o.3.is_finite());
        let mut prev: Vec<f32> = if stepped {
            current.to_vec()
        } else {
            Vec::new()
        };
        for row in rows.chunks_exact_mut(dof) {
            let (mut clamped, mut held) = (false, false);
            for &d in held_dims() {
                held |= current[d] != row[d];
                row[d] = current[d];
            }
            for &(d, lo, hi, ms) in owned_dims() {
                let asked = row[d];
                let limited = asked.clamp(lo, hi);
                let safe = if ms.is_finite() {
                    prev[d] + (limited - prev[d]).clamp(-ms, ms)
                } else {
                    limited
                };
                if safe != asked {
                    clamped = true;
                    out.max_clamp = out.max_clamp.max(f64::from((safe - asked).abs()));
                }
                row[d] = safe;
                if stepped {
                    prev[d] = safe;
                }
            }
            out.clamped_steps += u32::from(clamped);
            out.held_steps += u32::from(held && self.count_held);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;
    use crate::compile::Arm;

    fn robot(max_step: Option<f32>) -> RobotModel {
        RobotModel {
            name: None,
            dof: 4,
            arms: vec![
                Arm {
                    name: "left".into(),
                    joints: vec![0, 1],
                    gripper: Some(1),
                    limits: vec![[-1.0, 1.0], [0.0, 1.0]],
                    max_step,
                },
                Arm {
                    name: "right".into(),
                    joints: vec![2, 3],
                    gripper: Some(3),
                    limits: vec![[-1.0, 1.0], [0.0, 1.0]],
                    max_step,
                },
            ],
            state_names: Vec::new(),
            step_from: Default::default(),
            home: vec![0.0; 4],
        }
    }

    fn stage(dims: Vec<usize>) -> Stage {
        Stage {
            id: "s".into(),
            subtask: "s".into(),
            index: 0,
            prompt: "p".into(),
            arm: "left".into(),
            dims,
            threshold: 0.2,
            debounce: 1,
            hold: crate::spec::Hold::Still,
            min_stage_time: Duration::ZERO,
            timeout: Duration::from_secs(1),
            actions_per_chunk: 2,
            inference: crate::spec::Inference::Synchronous,
            faults: crate::compile::FaultHandling {
                reply_timeout: Duration::from_secs(1),
                max_consecutive: 3,
                backoff: Duration::ZERO,
                backoff_max: Duration::ZERO,
                hold_at_limit: false,
            },
            head: None,
            detector: None,
            on_timeout: Default::default(),
            on_failure: Default::default(),
            outputs: Vec::new(),
            recovers: None,
            budget: None,
            branch: None,
            evidence: None,
            confirm: None,
        }
    }

    #[test]
    fn limits_clamp_and_are_counted() {
        let g = Guardrails::new(&robot(None), &stage(vec![0, 1, 2, 3]));
        let mut rows = vec![1.5, 0.5, 0.0, 0.5, 0.2, -0.25, 0.0, 0.5];
        let i = g.apply(&[0.0, 0.5, 0.0, 0.5], &mut rows);
        assert_eq!(rows, [1.0, 0.5, 0.0, 0.5, 0.2, 0.0, 0.0, 0.5]);
        assert_eq!((i.clamped_steps, i.max_clamp, i.held_steps), (2, 0.5, 0));
    }

    #[test]
    fn the_arm_a_stage_does_not_own_holds_still() {
        let g = Guardrails::new(&robot(None), &stage(vec![0, 1]));
        let mut rows = vec![0.1, 0.5, 0.9, 0.9, 0.2, 0.5, 0.3, 0.1];
        let i = g.apply(&[0.0, 0.5, -0.2, 0.4], &mut rows);
        assert_eq!(rows, [0.1, 0.5, -0.2, 0.4, 0.2, 0.5, -0.2, 0.4]);
        assert_eq!((i.clamped_steps, i.held_steps), (0, 2));
    }

    #[test]
    fn in_a_branch_the_other_arm_is_held_but_not_counted() {
        let mut st = stage(vec![0, 1]);
        st.branch = Some("left".into());
        let g = Guardrails::new(&robot(None), &st);
        let mut rows = vec![0.1, 0.5, 0.9, 0.9, 0.2, 0.5, 0.3, 0.1];
        let i = g.apply(&[0.0, 0.5, -0.2, 0.4], &mut rows);
        // The rows are the same as outside a branch; the merger takes the other arm's values
        // from its own branch, so holding them here overrules nobody.
        assert_eq!(rows, [0.1, 0.5, -0.2, 0.4, 0.2, 0.5, -0.2, 0.4]);
        assert_eq!((i.clamped_steps, i.held_steps), (0, 0));
    }

    #[test]
    fn steps_are_limited_from_the_observed_state() {
        let g = Guardrails::new(&robot(Some(0.1)), &stage(vec![0, 1, 2, 3]));
        let mut rows = vec![0.5, 0.5, 0.0, 0.5, 0.5, 0.5, 0.0, 0.5];
        let i = g.apply(&[0.0, 0.5, 0.0, 0.5], &mut rows);
        assert_eq!(rows[0], 0.1);
        assert!((rows[4] - 0.2).abs() < 1e-6);
        assert_eq!(i.clamped_steps, 2);
        assert!((i.max_clamp - 0.4).abs() < 1e-6);
    }
}
