//! `next` rules and their conditions, and `recover` blocks.

use super::*;

impl Cx<'_> {
    /// One of a few words.
    pub(crate) fn keyword<T: Copy>(
        &mut self,
        node: &Node,
        field: &str,
        words: &[(&str, T)],
    ) -> Option<T> {
        if let NodeKind::Scalar(s) = &node.kind {
            if let Some((_, v)) = words.iter().find(|(w, _)| *w == &*s.text) {
                return Some(*v);
            }
        }
        let names: Vec<&str> = words.iter().map(|(w, _)| *w).collect();
        let found = match &node.kind {
            NodeKind::Scalar(s) => format!("`{}`", s.text),
            _ => node.type_name().to_owned(),
        };
        let mut d = Diagnostic::new(
            "unknown-keyword",
            format!("`{field}` must be {}, found {found}", or_list(&names)),
            node.span,
            &format!("expected {}", or_list(&names)),
        );
        if let NodeKind::Scalar(s) = &node.kind {
            if let Some(w) = did_you_mean(&s.text, &names) {
                d = d.with_help(format!("did you mean `{w}`?"));
            }
        }
        self.diags.push(d);
        None
    }

    pub(super) fn rules(&mut self, node: Option<&Node>) -> Option<Vec<Rule>> {
        let Some(node) = node else {
            return Some(Vec::new());
        };
        let items = self.seq(node, "next")?;
        let mut out = Vec::with_capacity(items.len());
        let mut ok = true;
        for item in items {
            match self.rule(item) {
                Some(r) => out.push(r),
                None => ok = false,
            }
        }
        ok.then_some(out)
    }

    pub(super) fn rule(&mut self, node: &Node) -> Option<Rule> {
        let f = self.fields(node, "a `next` rule", fields::RULE)?;
        let when = match f.get("when") {
            None => Some(None),
            Some(n) => self.cond(n, 0).map(Some),
        };
        let goto_node = f.require(self, "goto");
        let goto = goto_node.and_then(|n| self.target(n));
        let max = match f.get("max") {
            None => Some(None),
            Some(n) => self.integer_in(n, "max", 1, 1000).map(Some),
        };
        let c = self.confirmation(&f);
        Some(Rule {
            when: when?,
            goto: goto?,
            max: max?,
            confirm: c.confirm?,
            confirm_timeout_s: c.timeout?,
            if_no_operator: c.if_no_operator?,
            at: node.at(),
            goto_at: goto_node.unwrap_or(node).at(),
        })
    }

    /// A `goto` target: `end`, `abort`, an id, or a path of ids (`dish#2/spinach`).
    pub(super) fn target(&mut self, node: &Node) -> Option<String> {
        let t = self.string(node, "goto")?;
        let valid = t.split('/').all(|part| {
            let (id, rep) = match part.split_once('#') {
                Some((id, n)) => (id, Some(n)),
                None => (part, None),
            };
            let mut chars = id.chars();
            chars.next().is_some_and(|c| c.is_ascii_alphabetic())
                && chars.all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
                && rep.is_none_or(|n| n.parse::<u32>().is_ok_and(|k| k >= 1))
        });
        if !valid {
            self.err_help(
                "invalid-id",
                format!("`{t}` is not a valid target"),
                node,
                "invalid target",
                "a target is `end`, `abort`, a stage or group id, or a path such as `dish#2/spinach`"
                    .into(),
            );
            return None;
        }
        Some(t)
    }

    pub(super) fn cond(&mut self, node: &Node, depth: usize) -> Option<Cond> {
        let f = self.fields(node, "a condition", fields::CONDITION)?;
        let kinds: Vec<&str> = ["outcome", "attempt", "output", "all", "any", "not"]
            .into_iter()
            .filter(|k| f.get(k).is_some())
            .collect();
        if kinds.len() != 1 {
            self.err_help(
                "bad-condition",
                if kinds.is_empty() {
                    "a condition needs one of `outcome`, `attempt`, `output`, `all`, `any`, `not`"
                        .into()
                } else {
                    format!("a condition has one kind, found {}", kinds.join(" and "))
                },
                node,
                "one condition here",
                "combine several with `all: [...]` or `any: [...]`".into(),
            );
            return None;
        }
        if kinds[0] != "output" {
            if let Some(n) = f.get("above").or(f.get("below")) {
                self.err(
                    "bad-condition",
                    "`above` and `below` go with `output`".into(),
                    n,
                    "only for outputs",
                );
                return None;
            }
        }
        let sub = |cx: &mut Self, n: &Node| {
            if depth >= 16 {
                cx.err(
                    "too-deep",
                    "conditions nest at most 16 deep".into(),
                    n,
                    "too deep",
                );
                return None;
            }
            cx.cond(n, depth + 1)
        };
        match kinds[0] {
            "outcome" => {
                let n = f.get("outcome")?;
                self.outcome(n)
                    .map(|outcome| Cond::Outcome(OutcomeCond { outcome }))
            }
            "attempt" => {
                let n = f.get("attempt")?;
                let c = self.fields(n, "an attempt comparison", fields::COMPARE)?;
                let read = |cx: &mut Self, k: &str| match c.get(k) {
                    None => Some(None),
                    Some(v) => cx.integer_in(v, k, 1, 1000).map(Some),
                };
                let cmp = Compare {
                    at_least: read(self, "at_least")?,
                    at_most: read(self, "at_most")?,
                    equals: read(self, "equals")?,
                };
                if cmp == Compare::default() {
                    self.err_help(
                        "bad-condition",
                        "an attempt comparison needs `at_least`, `at_most` or `equals`".into(),
                        n,
                        "no bound",
                        "such as `attempt: {at_least: 2}`".into(),
                    );
                    return None;
                }
                Some(Cond::Attempt(AttemptCond { attempt: cmp }))
            }
            "output" => {
                let n = f.get("output")?;
                let name = self.output_name(n)?;
                let bound = |cx: &mut Self, k: &str| match f.get(k) {
                    None => Some(None),
                    Some(v) => cx.number(v, k).map(Some),
                };
                let (above, below) = (bound(self, "above")?, bound(self, "below")?);
                if above.is_none() == below.is_none() {
                    self.err_help(
                        "bad-condition",
                        format!(
                            "the condition on output `{name}` needs exactly one of `above` and `below`"
                        ),
                        node,
                        "one bound here",
                        "such as `{output: bowl_full, above: 0.5}`".into(),
                    );
                    return None;
                }
                Some(Cond::Output(OutputCond {
                    output: name,
                    above,
                    below,
                    at: n.at(),
                }))
            }
            kind @ ("all" | "any") => {
                let n = f.get(kind)?;
                let items = self.seq(n, kind)?;
                if items.is_empty() {
                    self.err(
                        "empty-list",
                        format!("`{kind}` needs at least one condition"),
                        n,
                        "empty",
                    );
                    return None;
                }
                let mut out = Vec::new();
                let mut ok = true;
                for i in items {
                    match sub(self, i) {
                        Some(c) => out.push(c),
                        None => ok = false,
                    }
                }
                if !ok {
                    return None;
                }
                Some(if kind == "all" {
                    Cond::All(AllCond { all: out })
                } else {
                    Cond::Any(AnyCond { any: out })
                })
            }
            _ => {
                let n = f.get("not")?;
                sub(self, n).map(|c| Cond::Not(NotCond { not: Box::new(c) }))
            }
        }
    }

    pub(super) fn outcome(&mut self, node: &Node) -> Option<OutcomeName> {
        self.keyword(
            node,
            "outcome",
            &[
                ("completion", OutcomeName::Completion),
                ("timeout", OutcomeName::Timeout),
                ("failure", OutcomeName::Failure),
            ],
        )
    }

    /// An output name: an id (letters, digits, `_`, `-`), not `p`.
    pub(super) fn output_name(&mut self, node: &Node) -> Option<String> {
        let name = self.string(node, "output")?;
        let mut chars = name.chars();
        let valid = chars.next().is_some_and(|c| c.is_ascii_alphabetic())
            && chars.all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
        if !valid || name == "p" {
            self.err_help(
                "invalid-id",
                format!("`{name}` is not a valid output name"),
                node,
                "invalid output name",
                "output names start with a letter and hold letters, digits, `_` and `-`; \
                 `p` is the completion probability itself"
                    .into(),
            );
            return None;
        }
        Some(name)
    }

    pub(super) fn recover(
        &mut self,
        node: Option<&Node>,
        arms: Option<&[String]>,
    ) -> Option<Option<Recover>> {
        let Some(node) = node else {
            return Some(None);
        };
        let f = self.fields(node, "`recover`", fields::RECOVER)?;
        let on = match f.get("on") {
            None => Some(vec![OutcomeName::Timeout, OutcomeName::Failure]),
            Some(n) => self.recover_on(n),
        };
        let retries = match f.get("retries") {
            None => Some(1),
            Some(n) => self.integer_in(n, "retries", 1, 100),
        };
        let with = f
            .require(self, "with")
            .and_then(|n| self.items(n, arms, "with", "a recovery"));
        Some(Some(Recover {
            on: on?,
            retries: retries?,
            with: with?,
            at: f.get("with").unwrap_or(node).at(),
        }))
    }

    /// `on: [timeout, failure]`: the outcomes a recovery starts on.
    pub(super) fn recover_on(&mut self, node: &Node) -> Option<Vec<OutcomeName>> {
        let items = self.seq(node, "on")?;
        let mut out: Vec<OutcomeName> = Vec::new();
        let mut ok = true;
        for i in items {
            match self.outcome(i) {
                Some(OutcomeName::Completion) => {
                    self.err_help(
                        "bad-condition",
                        "a recovery starts on `timeout` or `failure`, not on `completion`".into(),
                        i,
                        "not a failure",
                        "a completed stage needs no recovery; use `next` to branch on completion"
                            .into(),
                    );
                    ok = false;
                }
                Some(o) if !out.contains(&o) => out.push(o),
                Some(_) => {}
                None => ok = false,
            }
        }
        if ok && out.is_empty() {
            self.err(
                "empty-list",
                "`on` needs `timeout`, `failure` or both".into(),
                node,
                "empty",
            );
            ok = false;
        }
        ok.then_some(out)
    }
}
