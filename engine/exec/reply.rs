//! Checking a reply before the gate sees it: in time, well-formed, with a `p` from the reply,
//! the stage's head or its detector.

use super::*;

/// `fut`'s output, or `None` if `timer` finishes first (the future is then dropped).
pub(super) async fn with_timeout<T, F: Future<Output = T>>(
    timer: impl Future<Output = ()>,
    fut: F,
) -> Option<T> {
    tokio::pin!(fut);
    tokio::pin!(timer);
    tokio::select! {
        biased;
        out = &mut fut => Some(out),
        () = &mut timer => None,
    }
}

/// A reply the gate may see: in time, well-formed, with a `p` (its own, its head's, or the
/// detector's for the observation it answers).
pub(super) fn accept(
    raw: Option<Result<Reply, VlaError>>,
    latency: Duration,
    faults: &crate::compile::FaultHandling,
    dof: usize,
    signal: Option<&Signal>,
    on_budget: bool,
    scored: Option<Result<Scored, VlaError>>,
) -> Result<(Reply, Gated), VlaError> {
    let Some(r) = raw else {
        return Err(VlaError::new(
            "timeout",
            format!(
                "no reply within {:.3} s",
                faults.reply_timeout.as_secs_f64()
            ),
        ));
    };
    let r = r?;
    // A reply that came after the timeout is not acted upon, however good.
    if latency > faults.reply_timeout {
        return Err(VlaError::new(
            "late",
            format!(
                "reply after {:.3} s, past the {:.3} s timeout: ignored",
                latency.as_secs_f64(),
                faults.reply_timeout.as_secs_f64()
            ),
        ));
    }
    let mut r = check_reply(r, dof)?;
    let g = gated_p(&mut r, signal, on_budget, scored)?;
    Ok((r, g))
}

/// The `p` the gate sees and where it came from (`head`, `detector`; `None`: the reply).
pub(super) struct Gated {
    pub(super) p: f64,
    pub(super) source: Option<&'static str>,
}

/// The detector's score of the observation the VLA is asked with, when the stage's signal is
/// a detector. A detector that cannot read the observation is a fault of that inference,
/// naming the observation's field.
pub(super) fn detect(
    signal: Option<&Signal>,
    obs: &Observation,
    prompt: &str,
) -> Option<Result<Scored, VlaError>> {
    let d = signal?.detector()?;
    let images: Vec<crate::signal::detector::ImageRef<'_>> = obs
        .images
        .iter()
        .map(|i| crate::signal::detector::ImageRef {
            name: &i.name,
            shape: &i.shape,
            data: &i.data,
        })
        .collect();
    Some(d.score(&obs.state, &images, prompt).map_err(|e| match e {
        DetectorError::Input { field, message } => VlaError {
            kind: "detector".into(),
            field: Some(field),
            message,
        },
        other => VlaError::new("detector", other.to_string()),
    }))
}

/// With a detector, its `p` for the observation (and its named outputs, which take the place
/// of the reply's of the same names); with a head and features, the head's; else the reply's.
/// A stage on a time budget needs no `p` (the budget completes it): a reply without one is
/// taken as in progress, `p` 1 with `p_source: budget`.
pub(super) fn gated_p(
    r: &mut Reply,
    signal: Option<&Signal>,
    on_budget: bool,
    scored: Option<Result<Scored, VlaError>>,
) -> Result<Gated, VlaError> {
    if let Some(s) = scored {
        let s = s?;
        r.outputs.extend(s.outputs);
        return Ok(Gated {
            p: s.p,
            source: Some("detector"),
        });
    }
    match (signal.and_then(Signal::head), &r.features) {
        (Some(h), Some(f)) if h.has_outputs() => {
            let (p, outputs) = h
                .outputs(f)
                .map_err(|e| VlaError::malformed("features", e.to_string()))?;
            r.outputs.extend(outputs);
            Ok(Gated {
                p,
                source: Some("head"),
            })
        }
        (Some(h), Some(f)) => h
            .p(f)
            .map(|p| Gated {
                p,
                source: Some("head"),
            })
            .map_err(|e| VlaError::malformed("features", e.to_string())),
        _ if r.p.is_none() && on_budget => Ok(Gated {
            p: 1.0,
            source: Some("budget"),
        }),
        _ => r.p.map(|p| Gated { p, source: None }).ok_or_else(|| {
            VlaError::malformed(
                "p",
                if r.features.is_some() {
                    "missing, and the stage has no completion head for the features"
                } else {
                    "missing"
                },
            )
        }),
    }
}

/// Rejects replies that must never reach the robot, naming the field.
pub fn check_reply(r: Reply, dof: usize) -> Result<Reply, VlaError> {
    if let Some(p) = r.p {
        if !p.is_finite() || !(0.0..=1.0).contains(&p) {
            return Err(VlaError::malformed(
                "p",
                format!("p must be a number in [0, 1], got {p}"),
            ));
        }
    }
    let a = &r.actions;
    if a.horizon == 0 || a.dof != dof || a.data.len() != a.horizon * a.dof {
        return Err(VlaError::malformed(
            "actions",
            format!(
                "actions must have shape [H, {dof}] with H ≥ 1, got [{}, {}]",
                a.horizon, a.dof
            ),
        ));
    }
    // All finite is the common case: checked without an early exit, which vectorises.
    if !a.data.iter().fold(true, |ok, v| ok & v.is_finite())
        && let Some(i) = a.data.iter().position(|v| !v.is_finite())
    {
        return Err(VlaError::malformed(
            "actions",
            format!(
                "actions[{}][{}] is not finite ({})",
                i / dof,
                i % dof,
                a.data[i]
            ),
        ));
    }
    Ok(r)
}
