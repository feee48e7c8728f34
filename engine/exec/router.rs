//! The operator's requests while a parallel region runs: each goes to the branch it names (or,
//! when it names none, to the only branch running; a pause or resume to every running
//! branch), the branches' answers are combined into one, and an abort is the region's to
//! carry out. Requests are answered and recorded through the run's own [`Ctl`], as a stage
//! loop answers them.

use std::pin::Pin;
use std::task::{Context, Poll};

use tokio::sync::{mpsc, oneshot};

use super::Ctl;
use super::operator::{Ack, Action, Operated, Request};

/// A request sent to several branches, waiting for their answers.
type Fanout = (Request, Vec<(oneshot::Receiver<Ack>, Option<Option<Ack>>)>);

pub(super) struct Router {
    /// The region's id and its branches' names, for the answers.
    region: String,
    names: Vec<String>,
    /// Each branch's own request channel (none without an operator channel).
    lanes: Vec<mpsc::UnboundedSender<Request>>,
    fanouts: Vec<Fanout>,
}

impl Router {
    /// A router for the branches `names` of `region`; with `operator`, one request channel per
    /// branch, returned in order for the branches' [`Ctl`]s.
    pub(super) fn new(
        region: &str,
        names: Vec<String>,
        operator: bool,
    ) -> (Self, Vec<Option<mpsc::UnboundedReceiver<Request>>>) {
        let mut lanes = Vec::new();
        let mut receivers = Vec::new();
        for _ in &names {
            if operator {
                let (tx, rx) = mpsc::unbounded_channel();
                lanes.push(tx);
                receivers.push(Some(rx));
            } else {
                receivers.push(None);
            }
        }
        let router = Router {
            region: region.to_owned(),
            names,
            lanes,
            fanouts: Vec::new(),
        };
        (router, receivers)
    }

    /// Takes every request of the run's channel (`ctl.op`) that has come and every answer of
    /// the branches. `running`: which branches still run; `stopping`: the region is already
    /// stopping. Returns an abort accepted, for the region to carry out.
    pub(super) fn poll(
        &mut self,
        cx: &mut Context<'_>,
        ctl: &mut Ctl<'_>,
        running: &[bool],
        stopping: bool,
    ) -> Option<Operated> {
        let mut abort = None;
        while let Some(rx) = ctl.op.as_mut() {
            let Poll::Ready(r) = rx.poll_recv(cx) else {
                break;
            };
            let Some(mut req) = r else {
                ctl.op = None;
                break;
            };
            match self.route(&req, running, stopping || abort.is_some()) {
                Err(why) => ctl.record(&mut req, Err(why)),
                Ok(Route::Abort) => {
                    ctl.record(&mut req, Ok("aborting"));
                    abort = Some(Operated {
                        action: Action::Abort,
                        origin: req.origin.clone(),
                    });
                }
                Ok(Route::To(targets)) => self.send(req, targets),
            }
        }
        self.collect(cx);
        abort
    }

    /// Where a request goes, or why it is refused.
    fn route(&self, req: &Request, running: &[bool], stopping: bool) -> Result<Route, String> {
        if let Action::Invalid { error, .. } = &req.action {
            return Err(error.clone());
        }
        if req.action == Action::Abort {
            return match stopping {
                true => Err("the run is already stopping".into()),
                false => Ok(Route::Abort),
            };
        }
        let names = self.names.join(", ");
        match req.branch.as_deref() {
            Some(b) => match self.names.iter().position(|n| n == b) {
                Some(k) if running[k] => Ok(Route::To(vec![k])),
                Some(_) => Err(format!("branch `{b}` has ended")),
                None => Err(format!(
                    "no branch `{b}` in `{}`; its branches are {names}",
                    self.region
                )),
            },
            None => {
                let live: Vec<usize> = (0..running.len()).filter(|&k| running[k]).collect();
                let everywhere = matches!(req.action, Action::Pause | Action::Resume);
                if live.len() == 1 || everywhere {
                    Ok(Route::To(live))
                } else {
                    Err(format!(
                        "`{}` runs branches {names}: name one (--branch)",
                        self.region
                    ))
                }
            }
        }
    }

    /// Sends a copy of `req` to each target branch; the answers are combined later.
    fn send(&mut self, req: Request, targets: Vec<usize>) {
        let mut replies = Vec::new();
        for k in targets {
            let (tx, rx) = oneshot::channel();
            let copy = Request {
                action: req.action.clone(),
                branch: Some(self.names[k].clone()),
                stage: req.stage.clone(),
                origin: req.origin.clone(),
                reply: Some(tx),
            };
            if let Some(lane) = self.lanes.get(k) {
                let _ = lane.send(copy);
            }
            replies.push((rx, None));
        }
        self.fanouts.push((req, replies));
    }

    /// Answers each request once every branch it went to has answered.
    pub(super) fn collect(&mut self, cx: &mut Context<'_>) {
        self.fanouts.retain_mut(|(req, replies)| {
            for (rx, got) in replies.iter_mut() {
                if got.is_none() {
                    if let Poll::Ready(a) = Pin::new(rx).poll(cx) {
                        *got = Some(a.ok());
                    }
                }
            }
            if replies.iter().any(|(_, got)| got.is_none()) {
                return true;
            }
            let acks = replies.iter().map(|(_, got)| got.clone().flatten());
            req.answer(combine(req, acks));
            false
        });
    }
}

enum Route {
    /// To these branches.
    To(Vec<usize>),
    /// The whole region stops.
    Abort,
}

/// One answer for a request sent to several branches: accepted if any branch accepted it,
/// each branch's state (and any refusal) named.
fn combine(req: &Request, acks: impl Iterator<Item = Option<Ack>>) -> Ack {
    let mut ok = false;
    let mut states = Vec::new();
    let mut errors = Vec::new();
    for a in acks.flatten() {
        ok |= a.ok;
        let b = a.branch.unwrap_or_default();
        if let Some(s) = a.state {
            states.push(format!("{b}: {s}"));
        }
        if let Some(e) = a.error {
            errors.push(format!("{b}: {e}"));
        }
    }
    Ack {
        ok,
        action: req.action.name().into(),
        state: (!states.is_empty()).then(|| states.join(", ")),
        stage: None,
        branch: req.branch.clone(),
        error: (!errors.is_empty()).then(|| errors.join("; ")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn router(operator: bool) -> (Router, Vec<Option<mpsc::UnboundedReceiver<Request>>>) {
        Router::new("pack", vec!["left".into(), "right".into()], operator)
    }

    fn request(action: Action, branch: Option<&str>) -> Request {
        let (mut r, _) = Request::new(action, "test");
        r.branch = branch.map(str::to_owned);
        r
    }

    #[test]
    fn a_request_goes_to_the_branch_it_names_or_to_the_only_one_running() {
        let (r, _) = router(true);
        let both = [true, true];
        let to = |req: &Request, running: &[bool]| match r.route(req, running, false) {
            Ok(Route::To(k)) => Ok(k),
            Ok(Route::Abort) => Err("abort".to_owned()),
            Err(e) => Err(e),
        };
        assert_eq!(
            to(&request(Action::Skip, Some("right")), &both),
            Ok(vec![1])
        );
        assert_eq!(
            to(&request(Action::Skip, None), &both),
            Err("`pack` runs branches left, right: name one (--branch)".into())
        );
        assert_eq!(
            to(&request(Action::Skip, None), &[false, true]),
            Ok(vec![1])
        );
        // A pause and a resume go to every branch running.
        assert_eq!(to(&request(Action::Pause, None), &both), Ok(vec![0, 1]));
        assert_eq!(
            to(&request(Action::Skip, Some("left")), &[false, true]),
            Err("branch `left` has ended".into())
        );
        assert_eq!(
            to(&request(Action::Skip, Some("wrist")), &both),
            Err("no branch `wrist` in `pack`; its branches are left, right".into())
        );
        assert!(matches!(
            r.route(&request(Action::Abort, Some("left")), &both, false),
            Ok(Route::Abort)
        ));
        assert_eq!(
            to(&request(Action::Abort, None), &both).err(),
            Some("abort".into())
        );
        assert!(matches!(
            r.route(&request(Action::Abort, None), &both, true),
            Err(e) if e == "the run is already stopping"
        ));
    }

    #[test]
    fn the_answers_of_several_branches_are_combined_into_one() {
        let (mut r, mut lanes) = router(true);
        let (req, mut answer) = Request::new(Action::Pause, "test");
        r.send(req, vec![0, 1]);
        let waker = std::task::Waker::noop();
        let mut cx = Context::from_waker(waker);
        let mut got: Vec<Request> = lanes
            .iter_mut()
            .map(|l| l.as_mut().unwrap().try_recv().unwrap())
            .collect();
        assert_eq!(got[0].branch.as_deref(), Some("left"));
        got[0].answer(Ack {
            ok: true,
            action: "pause".into(),
            state: Some("paused".into()),
            stage: Some("gummies".into()),
            branch: Some("left".into()),
            error: None,
        });
        r.collect(&mut cx);
        // One answer is not enough.
        assert!(answer.try_recv().is_err());
        got[1].answer(Ack {
            ok: false,
            action: "pause".into(),
            state: Some("homing".into()),
            stage: Some("snickers#1".into()),
            branch: Some("right".into()),
            error: Some("`snickers#1` is going home; ask again once it is home".into()),
        });
        r.collect(&mut cx);
        let ack = answer.try_recv().unwrap();
        assert!(ack.ok, "accepted by one branch");
        assert_eq!(ack.state.as_deref(), Some("left: paused, right: homing"));
        assert_eq!(
            ack.error.as_deref(),
            Some("right: `snickers#1` is going home; ask again once it is home")
        );
        assert!(r.fanouts.is_empty());
    }
}
