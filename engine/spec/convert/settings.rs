//! Stage settings: `defaults` and a subtask's own, policies, faults, confirmations, the gate
//! and the completion mode.

use super::*;

impl Cx<'_> {
    pub(super) fn policy(&mut self, node: &Node, field: &str) -> Option<Policy> {
        if let NodeKind::Scalar(s) = &node.kind {
            return match s.resolve() {
                Value::Str("abort") => Some(Policy::Final(FinalPolicy::Abort)),
                Value::Str("skip") => Some(Policy::Final(FinalPolicy::Skip)),
                Value::Str("retry") => {
                    self.err_help(
                        "wrong-type",
                        format!("`{field}: retry` needs a count"),
                        node,
                        "how many retries?",
                        format!(
                            "write `{field}: {{retry: 2}}` or `{field}: {{retry: 2, then: skip}}`"
                        ),
                    );
                    None
                }
                _ => {
                    let found = &*s.text;
                    let mut d = Diagnostic::new(
                        "unknown-policy",
                        format!(
                            "`{field}` must be `abort`, `skip` or `{{retry: N}}`, found `{found}`"
                        ),
                        node.span,
                        "unknown policy",
                    );
                    if let Some(s) = did_you_mean(found, &["abort", "skip"]) {
                        d = d.with_help(format!("did you mean `{s}`?"));
                    }
                    self.diags.push(d);
                    None
                }
            };
        }
        let f = self.fields(node, "a retry policy", fields::RETRY)?;
        let retry = f
            .require(self, "retry")
            .and_then(|n| self.integer_in(n, "retry", 1, 100));
        let then = match f.get("then") {
            None => Some(FinalPolicy::Abort),
            Some(n) => self.final_policy(n),
        };
        Some(Policy::Retry(RetryPolicy {
            retry: retry?,
            then: then?,
        }))
    }

    pub(super) fn faults(&mut self, node: &Node) -> Option<Faults> {
        let f = self.fields(node, "`faults`", fields::FAULTS)?;
        let num = |cx: &mut Self, name: &str, min: f64| match f.get(name) {
            None => Some(None),
            Some(n) => cx.number_in(n, name, min, None).map(Some),
        };
        let reply_timeout_s = num(self, "reply_timeout_s", 0.001);
        let backoff_s = num(self, "backoff_s", 0.0);
        let backoff_max_s = num(self, "backoff_max_s", 0.0);
        let max_consecutive = match f.get("max_consecutive") {
            None => Some(None),
            Some(n) => self.integer_in(n, "max_consecutive", 1, 1000).map(Some),
        };
        let on_limit = match f.get("on_limit") {
            None => Some(None),
            Some(n) => match &n.kind {
                NodeKind::Scalar(s) if &*s.text == "abort" => Some(Some(OnLimit::Abort)),
                NodeKind::Scalar(s) if &*s.text == "hold" => Some(Some(OnLimit::Hold)),
                _ => {
                    self.err_help(
                        "unknown-policy",
                        format!("`on_limit` must be `abort` or `hold`, found {}", n.type_name()),
                        n,
                        "expected abort or hold",
                        "`abort` fails the stage; `hold` keeps the robot still and waits for the VLA".into(),
                    );
                    None
                }
            },
        };
        Some(Faults {
            reply_timeout_s: reply_timeout_s?,
            max_consecutive: max_consecutive?,
            backoff_s: backoff_s?,
            backoff_max_s: backoff_max_s?,
            on_limit: on_limit?,
        })
    }

    /// `confirm: operator`, `confirm_timeout_s`, `if_no_operator`.
    pub(super) fn confirmation(&mut self, f: &Fields<'_>) -> Confirmation {
        let confirm = match f.get("confirm") {
            None => Some(None),
            Some(n) => match &n.kind {
                NodeKind::Scalar(s) if &*s.text == "operator" => Some(Some(ConfirmBy::Operator)),
                _ => {
                    let found = n.type_name();
                    self.err_help(
                        "unknown-confirm",
                        format!("`confirm` must be `operator`, found {found}"),
                        n,
                        "expected operator",
                        "`confirm: operator` waits at the stage's completion for the operator's \
                         `confirm` or `reject`"
                            .into(),
                    );
                    None
                }
            },
        };
        let timeout = match f.get("confirm_timeout_s") {
            None => Some(None),
            Some(n) => self.number_in(n, "confirm_timeout_s", 0.0, None).map(Some),
        };
        let if_no_operator = match f.get("if_no_operator") {
            None => Some(None),
            Some(n) => {
                let words = ["proceed", "hold", "abort"];
                let text = match &n.kind {
                    NodeKind::Scalar(s) => Some(&*s.text),
                    _ => None,
                };
                match text {
                    Some("proceed") => Some(Some(IfNoOperator::Proceed)),
                    Some("hold") => Some(Some(IfNoOperator::Hold)),
                    Some("abort") => Some(Some(IfNoOperator::Abort)),
                    _ => {
                        let found = n.type_name();
                        let mut d = Diagnostic::new(
                            "unknown-if-no-operator",
                            format!(
                                "`if_no_operator` must be {}, found {found}",
                                or_list(&words)
                            ),
                            n.span,
                            "unknown choice",
                        );
                        if let Some(s) = text.and_then(|t| did_you_mean(t, &words)) {
                            d = d.with_help(format!("did you mean `{s}`?"));
                        }
                        self.diags.push(d);
                        None
                    }
                }
            }
        };
        Confirmation {
            confirm,
            timeout,
            if_no_operator,
        }
    }

    pub(super) fn inference(&mut self, n: &Node) -> Option<Inference> {
        match &n.kind {
            NodeKind::Scalar(s) if &*s.text == "synchronous" => Some(Inference::Synchronous),
            NodeKind::Scalar(s) if &*s.text == "pipelined" => Some(Inference::Pipelined),
            _ => {
                let found = n.type_name();
                self.err_help(
                    "unknown-inference",
                    format!("`inference` must be `synchronous` or `pipelined`, found {found}"),
                    n,
                    "expected synchronous or pipelined",
                    "`pipelined` asks the next inference while a chunk executes".into(),
                );
                None
            }
        }
    }

    pub(super) fn final_policy(&mut self, node: &Node) -> Option<FinalPolicy> {
        let text = match &node.kind {
            NodeKind::Scalar(s) => Some(&*s.text),
            _ => None,
        };
        match text {
            Some("abort") => Some(FinalPolicy::Abort),
            Some("skip") => Some(FinalPolicy::Skip),
            _ => {
                self.err_help(
                    "unknown-policy",
                    format!(
                        "`then` must be `abort` or `skip`, found {}",
                        node.type_name()
                    ),
                    node,
                    "expected abort or skip",
                    "`then` says what happens once the retries are used up".into(),
                );
                None
            }
        }
    }

    pub(super) fn defaults(&mut self, node: &Node) -> Option<Defaults> {
        let f = self.fields(node, "`defaults`", fields::DEFAULTS)?;
        Some(Defaults::default().with(self.overrides(&f)?))
    }

    /// The stage settings shared by `defaults`, a group's `defaults` and subtasks, each
    /// optional; `None` when one of them is invalid (every one is read, so that each error is
    /// reported).
    pub(super) fn overrides(&mut self, f: &Fields<'_>) -> Option<Settings> {
        fn opt<T>(v: Option<&Node>, read: impl FnOnce(&Node) -> Option<T>) -> Option<Option<T>> {
            match v {
                None => Some(None),
                Some(n) => read(n).map(Some),
            }
        }
        let threshold = opt(f.get("threshold"), |n| {
            self.number_in(n, "threshold", 0.0, Some(1.0))
        });
        let debounce = opt(f.get("debounce"), |n| {
            self.integer_in(n, "debounce", 1, 100)
        });
        let hold = opt(f.get("hold"), |n| {
            self.keyword(
                n,
                "hold",
                &[
                    ("still", crate::spec::Hold::Still),
                    ("work", crate::spec::Hold::Work),
                ],
            )
        });
        let min_stage_time_s = opt(f.get("min_stage_time_s"), |n| {
            self.number_in(n, "min_stage_time_s", 0.0, None)
        });
        let timeout_s = opt(f.get("timeout_s"), |n| {
            self.number_in(n, "timeout_s", 0.001, None)
        });
        let actions_per_chunk = opt(f.get("actions_per_chunk"), |n| {
            self.integer_in(n, "actions_per_chunk", 1, 10_000)
        });
        let inference = opt(f.get("inference"), |n| self.inference(n));
        let on_timeout = opt(f.get("on_timeout"), |n| self.policy(n, "on_timeout"));
        let on_failure = opt(f.get("on_failure"), |n| self.policy(n, "on_failure"));
        let faults = opt(f.get("faults"), |n| self.faults(n));
        let completion = opt(f.get("completion"), |n| self.completion(n));
        let gate = opt(f.get("gate"), |n| self.gate(n));
        let confirm = self.confirmation(f);
        let head = opt(f.get("head"), |n| self.file(n, "head"));
        let detector = opt(f.get("detector"), |n| self.file(n, "detector"));
        Some(Settings {
            threshold: threshold?,
            debounce: debounce?,
            hold: hold?,
            min_stage_time_s: min_stage_time_s?,
            timeout_s: timeout_s?,
            actions_per_chunk: actions_per_chunk?,
            inference: inference?,
            on_timeout: on_timeout?,
            on_failure: on_failure?,
            faults: faults?,
            head: head?,
            detector: detector?,
            completion: completion?,
            gate: gate?,
            confirm: confirm.confirm?,
            confirm_timeout_s: confirm.timeout?,
            if_no_operator: confirm.if_no_operator?,
        })
    }

    /// A group's `defaults`: the stage settings, each optional.
    pub(super) fn settings(&mut self, node: &Node) -> Option<Settings> {
        let f = self.fields(node, "a group's `defaults`", fields::SETTINGS)?;
        self.overrides(&f)
    }

    /// `gate: {kind: threshold}` or `{kind: evidence, early, horizon, progress, done}`.
    pub(super) fn gate(&mut self, node: &Node) -> Option<GateSpec> {
        let f = self.fields(node, "`gate`", fields::GATE)?;
        #[derive(Clone, Copy)]
        enum Kind {
            Threshold,
            Evidence,
        }
        let kind = f.require(self, "kind").and_then(|n| {
            self.keyword(
                n,
                "kind",
                &[("threshold", Kind::Threshold), ("evidence", Kind::Evidence)],
            )
        })?;
        if let Kind::Threshold = kind {
            let extra: Vec<&str> = ["early", "horizon", "progress", "done", "onset", "parts"]
                .into_iter()
                .filter(|k| f.get(k).is_some())
                .collect();
            if let Some(k) = extra.first() {
                let n = f.get(k).expect("present");
                self.err_help(
                    "unknown-field",
                    format!("`{k}` is a setting of the evidence gate, not of `kind: threshold`"),
                    n,
                    "not for this gate",
                    "the threshold gate reads `threshold` and `debounce`; write `kind: evidence` \
                     for an evidence gate"
                        .into(),
                );
                return None;
            }
            return Some(GateSpec::Threshold);
        }
        let early = f.require(self, "early").and_then(|n| {
            let v = self.number(n, "early")?;
            if v > 0.0 && v <= 0.5 {
                return Some(v);
            }
            self.err_help(
                "out-of-range",
                format!("`early` must be more than 0 and at most 0.5, found {v}"),
                n,
                "must be in (0, 0.5]",
                "the probability that a stage is left while its work is in progress, such as \
                 0.001"
                    .into(),
            );
            None
        });
        let horizon = match f.get("horizon") {
            None => Some(500),
            Some(n) => self.integer_in(n, "horizon", 1, 1_000_000),
        };
        let progress = f
            .require(self, "progress")
            .and_then(|n| self.histogram(n, "progress"));
        let done = f
            .require(self, "done")
            .and_then(|n| self.histogram(n, "done"));
        let mismatch = matches!((&progress, &done), (Some(p), Some(d)) if p.len() != d.len());
        if let (true, Some(progress), Some(done)) = (mismatch, &progress, &done) {
            let n = f.get("done").expect("required above");
            self.err_help(
                "length-mismatch",
                format!(
                    "`done` has {} bins and `progress` {}: they must be the same bins",
                    done.len(),
                    progress.len()
                ),
                n,
                "other bins",
                "`seqrun sweep --fit-gate TRACE...` writes both from recorded traces".into(),
            );
            return None;
        }
        let onset = match f.get("onset") {
            None => Some(Vec::new()),
            Some(n) => self.weights(n, "onset", 100_000),
        };
        let parts = match (f.get("parts"), &done) {
            (None, _) => Some(Vec::new()),
            (Some(n), done) => self.parts(n, done.as_ref().map(Vec::len)),
        };
        if let (Some(n), None) = (f.get("parts"), f.get("onset")) {
            self.err_help(
                "missing-field",
                "`parts` needs `onset`: it says how `p` looks along the work, `onset` when the \
                 work gets done"
                    .into(),
                n,
                "without `onset`",
                "`seqrun sweep --fit-gate TRACE... --onset` writes both".into(),
            );
            return None;
        }
        let (early, horizon, progress, done) = (early?, horizon?, progress?, done?);
        Some(GateSpec::Evidence(EvidenceGate {
            early,
            horizon,
            progress,
            done,
            onset: onset?,
            parts: parts?,
        }))
    }

    /// `parts`: 1 to 100 histograms, over the bins of `done`.
    pub(super) fn parts(&mut self, node: &Node, bins: Option<usize>) -> Option<Vec<Vec<f64>>> {
        let items = self.seq(node, "parts")?;
        if !(1..=100).contains(&items.len()) {
            self.err(
                "out-of-range",
                format!(
                    "`parts` must have 1 to 100 histograms, found {}",
                    items.len()
                ),
                node,
                "1 to 100 histograms",
            );
            return None;
        }
        let mut out = Vec::with_capacity(items.len());
        let mut ok = true;
        for item in items {
            let Some(h) = self.histogram(item, "parts") else {
                ok = false;
                continue;
            };
            if let Some(b) = bins.filter(|&b| b != h.len()) {
                self.err_help(
                    "length-mismatch",
                    format!(
                        "this `parts` histogram has {} bins and `done` {b}: they must be the \
                         same bins",
                        h.len()
                    ),
                    item,
                    "other bins",
                    "`seqrun sweep --fit-gate TRACE... --onset` writes them from recorded traces"
                        .into(),
                );
                ok = false;
            }
            out.push(h);
        }
        ok.then_some(out)
    }

    /// A histogram: 2 to 200 weights, none negative, not all zero.
    pub(super) fn histogram(&mut self, node: &Node, field: &str) -> Option<Vec<f64>> {
        self.weights(node, field, 200)
    }

    /// 2 to `max` weights, none negative, not all zero.
    pub(super) fn weights(&mut self, node: &Node, field: &str, max: usize) -> Option<Vec<f64>> {
        let items = self.seq(node, field)?;
        if !(2..=max).contains(&items.len()) {
            self.err(
                "out-of-range",
                format!("`{field}` must have 2 to {max} bins, found {}", items.len()),
                node,
                &format!("2 to {max} bins"),
            );
            return None;
        }
        let mut out = Vec::with_capacity(items.len());
        for item in items {
            out.push(self.number_in(item, field, 0.0, None)?);
        }
        if out.iter().sum::<f64>() <= 0.0 {
            self.err(
                "out-of-range",
                format!("`{field}` has no weight: every bin is 0"),
                node,
                "all zero",
            );
            return None;
        }
        Some(out)
    }

    /// `completion: {budget_s: S}`.
    pub(super) fn completion(&mut self, node: &Node) -> Option<Completion> {
        let f = self.fields(node, "`completion`", fields::COMPLETION)?;
        let budget = f
            .require(self, "budget_s")
            .and_then(|n| self.number_in(n, "budget_s", 0.001, None));
        Some(Completion { budget_s: budget? })
    }
}
