//! The `robot` block: arms, their joints and limits, the step limit, the home pose.

use super::*;

impl Cx<'_> {
    pub(super) fn robot(&mut self, node: &Node) -> Option<RobotSpec> {
        let f = self.fields(node, "`robot`", fields::ROBOT)?;
        let name = match f.get("name") {
            None => Some(None),
            Some(n) => self.string(n, "name").map(Some),
        };
        let dof = f
            .require(self, "dof")
            .and_then(|n| self.integer_in(n, "dof", 1, 1024));
        let arms_node = f.require(self, "arms");
        let arms = arms_node.and_then(|n| self.arms(n, dof));
        let home_node = f.require(self, "home");
        let home = home_node.and_then(|n| self.home(n, dof, arms.as_ref()));
        let max_step = self.max_step(&f);
        let cameras = self.cameras(f.get("cameras"));
        let state_dim = self.state_dim(f.get("state_dim"), dof);
        let state = self.state_names(f.get("state"), dof, state_dim.flatten(), f.get("state_dim"));
        let step_from = match f.get("step_from") {
            None => Some(None),
            Some(n) => self
                .keyword(
                    n,
                    "step_from",
                    &[("state", StepFrom::State), ("command", StepFrom::Command)],
                )
                .map(Some),
        };
        Some(RobotSpec {
            name: name?,
            dof: dof?,
            arms: arms?,
            home: home?,
            max_step: max_step?,
            cameras: cameras?,
            state_dim: state_dim?,
            state: state?,
            step_from: step_from?,
        })
    }

    /// The optional `state` names: each once, at least `dof` of them, as many as `state_dim`
    /// when both are given; outer `None`: invalid.
    fn state_names(
        &mut self,
        node: Option<&Node>,
        dof: Option<u32>,
        state_dim: Option<u32>,
        state_dim_node: Option<&Node>,
    ) -> Option<Vec<String>> {
        let names = self.unique(
            node,
            "state",
            ("state value", "named", "second naming"),
            |cx, n| cx.string(n, "state value"),
        )?;
        let Some(node) = node else {
            return Some(names);
        };
        let n = names.len();
        if let Some(d) = dof.filter(|&d| (n as u64) < u64::from(d)) {
            self.err_help(
                "length-mismatch",
                format!("`state` names {n} values, fewer than the robot's {d} positions"),
                node,
                &format!("expected at least {d} names"),
                "the state is the robot's `dof` positions, then whatever else it measures".into(),
            );
            return None;
        }
        if let (Some(v), Some(at)) = (state_dim, state_dim_node) {
            if v as usize != n {
                self.err_help(
                    "length-mismatch",
                    format!("`state` names {n} values but `state_dim` says {v}"),
                    node,
                    &format!("expected {v} names"),
                    format!(
                        "`state_dim` (line {}) and `state` must agree; `state` alone is enough",
                        line_col(self.text, at.span.start).0
                    ),
                );
                return None;
            }
        }
        Some(names)
    }

    /// The task's `end`: `home`, `stay`, or `{pose: [...]}` within the arms' limits; outer
    /// `None`: invalid.
    pub(super) fn end(
        &mut self,
        node: Option<&Node>,
        robot: Option<&RobotSpec>,
    ) -> Option<Option<End>> {
        let Some(node) = node else {
            return Some(None);
        };
        if let NodeKind::Map(_) = &node.kind {
            let f = self.fields(node, "`end`", fields::END_POSE)?;
            let pose = f.require(self, "pose")?;
            let dof = robot.map(|r| r.dof);
            let values = self.pose(pose, "end.pose", dof, robot.map(|r| &r.arms))?;
            return Some(Some(End::Pose(EndPose { pose: values })));
        }
        self.keyword(
            node,
            "end",
            &[("home", EndMotion::Home), ("stay", EndMotion::Stay)],
        )
        .map(|m| Some(End::Motion(m)))
    }

    /// An optional `state_dim`, at least `dof` (the state starts with the positions); outer
    /// `None`: invalid.
    fn state_dim(&mut self, node: Option<&Node>, dof: Option<u32>) -> Option<Option<u32>> {
        let Some(n) = node else {
            return Some(None);
        };
        let v = self.integer_in(n, "state_dim", 1, 4096)?;
        if let Some(dof) = dof.filter(|&d| v < d) {
            self.err_help(
                "out-of-range",
                format!("`state_dim` must be at least `dof` ({dof}), found {v}"),
                n,
                "fewer values than the robot's positions",
                "the state is the robot's `dof` positions, then whatever else it measures".into(),
            );
            return None;
        }
        Some(Some(v))
    }

    pub(super) fn arms(
        &mut self,
        node: &Node,
        dof: Option<u32>,
    ) -> Option<BTreeMap<String, ArmSpec>> {
        let NodeKind::Map(entries) = &node.kind else {
            self.wrong_type(node, "arms", "a mapping from arm names to arms");
            return None;
        };
        if entries.is_empty() {
            self.err(
                "empty-list",
                "`arms` must define at least one arm".into(),
                node,
                "no arms",
            );
            return None;
        }
        let mut arms = BTreeMap::new();
        let mut owner: HashMap<u32, String> = HashMap::new();
        let mut ok = true;
        for (k, v) in entries {
            let Some(name) = self.stage_id(k, "arm name") else {
                ok = false;
                continue;
            };
            if name == BOTH {
                self.err_help(
                    "reserved-name",
                    "`both` is built in and cannot be defined".into(),
                    k,
                    "reserved",
                    "`arm: both` already means every arm the file defines".into(),
                );
                ok = false;
                continue;
            }
            if arms.contains_key(&name) {
                self.err(
                    "duplicate-id",
                    format!("arm `{name}` is defined twice"),
                    k,
                    "second definition",
                );
                ok = false;
                continue;
            }
            let Some(arm) = self.arm(v, &name, dof) else {
                ok = false;
                continue;
            };
            for j in &arm.joints {
                if let Some(other) = owner.insert(*j, name.clone()) {
                    self.err(
                        "overlapping-arms",
                        format!("dimension {j} is owned by both `{other}` and `{name}`"),
                        v,
                        "overlaps another arm",
                    );
                    ok = false;
                }
            }
            arms.insert(name, arm);
        }
        ok.then_some(arms)
    }

    pub(super) fn arm(&mut self, node: &Node, name: &str, dof: Option<u32>) -> Option<ArmSpec> {
        let f = self.fields(node, "an arm", fields::ARM)?;
        let joints_node = f.require(self, "joints");
        let joints = joints_node.and_then(|n| {
            let items = self.seq(n, "joints")?;
            if items.is_empty() {
                self.err(
                    "empty-list",
                    format!("arm `{name}` owns no joints"),
                    n,
                    "empty",
                );
                return None;
            }
            let max = dof.map_or(1023, |d| i64::from(d) - 1);
            let mut out = Vec::new();
            let mut ok = true;
            for item in items {
                match self.integer_in(item, "joint index", 0, max) {
                    Some(j) if out.contains(&j) => {
                        self.err(
                            "duplicate-id",
                            format!("joint {j} is listed twice"),
                            item,
                            "duplicate",
                        );
                        ok = false;
                    }
                    Some(j) => out.push(j),
                    None => ok = false,
                }
            }
            ok.then_some(out)
        });
        let gripper = match f.get("gripper") {
            None => Some(None),
            Some(n) => {
                let g = self.integer_in(n, "gripper", 0, 1023);
                match (g, &joints) {
                    (Some(g), Some(j)) if !j.contains(&g) => {
                        self.err(
                            "bad-reference",
                            format!("gripper {g} is not one of the joints of arm `{name}`"),
                            n,
                            "not among `joints`",
                        );
                        None
                    }
                    (g, _) => g.map(Some),
                }
            }
        };
        let limits_node = f.require(self, "limits");
        let limits = limits_node.and_then(|n| {
            let items = self.seq(n, "limits")?;
            let mut out = Vec::new();
            let mut ok = true;
            for item in items {
                match self.limit(item) {
                    Some(l) => out.push(l),
                    None => ok = false,
                }
            }
            if let (true, Some(j)) = (ok, &joints) {
                if out.len() != j.len() {
                    self.err(
                        "length-mismatch",
                        format!(
                            "arm `{name}` has {} joints but {} limits",
                            j.len(),
                            out.len()
                        ),
                        n,
                        "one `[lower, upper]` per joint",
                    );
                    ok = false;
                }
            }
            ok.then_some(out)
        });
        let max_step = self.max_step(&f);
        Some(ArmSpec {
            joints: joints?,
            gripper: gripper?,
            limits: limits?,
            max_step: max_step?,
        })
    }

    /// An optional `max_step`; outer `None`: invalid.
    pub(super) fn max_step(&mut self, f: &Fields<'_>) -> Option<Option<f64>> {
        match f.get("max_step") {
            None => Some(None),
            Some(n) => {
                let v = self.number(n, "max_step")?;
                if v <= 0.0 {
                    self.err(
                        "out-of-range",
                        format!("`max_step` must be greater than 0, found {v}"),
                        n,
                        "must be > 0",
                    );
                    return None;
                }
                Some(Some(v))
            }
        }
    }

    pub(super) fn limit(&mut self, node: &Node) -> Option<[f64; 2]> {
        let items = self.seq(node, "limits entry")?;
        if items.len() != 2 {
            self.wrong_type(node, "limits entry", "a pair `[lower, upper]`");
            return None;
        }
        let lo = self.number(&items[0], "lower limit");
        let hi = self.number(&items[1], "upper limit");
        let (lo, hi) = (lo?, hi?);
        if lo >= hi {
            self.err(
                "out-of-range",
                format!("lower limit {lo} is not below upper limit {hi}"),
                node,
                "empty range",
            );
            return None;
        }
        Some([lo, hi])
    }

    pub(super) fn home(
        &mut self,
        node: &Node,
        dof: Option<u32>,
        arms: Option<&BTreeMap<String, ArmSpec>>,
    ) -> Option<Vec<f64>> {
        self.pose(node, "home", dof, arms)
    }

    /// A pose (`home`, `end.pose`): one number per dimension, within the arms' limits.
    fn pose(
        &mut self,
        node: &Node,
        field: &str,
        dof: Option<u32>,
        arms: Option<&BTreeMap<String, ArmSpec>>,
    ) -> Option<Vec<f64>> {
        let items = self.seq(node, field)?;
        let mut values = Vec::with_capacity(items.len());
        let mut ok = true;
        for item in items {
            match self.number(item, field) {
                Some(v) => values.push(v),
                None => ok = false,
            }
        }
        if let Some(d) = dof {
            if items.len() != d as usize {
                self.err(
                    "length-mismatch",
                    format!(
                        "`{field}` has {} values but the robot has {d} dimensions",
                        items.len()
                    ),
                    node,
                    &format!("expected {d} values"),
                );
                return None;
            }
        }
        if !ok {
            return None;
        }
        if let Some(arms) = arms {
            for (name, arm) in arms {
                for (j, [lo, hi]) in arm.joints.iter().zip(&arm.limits) {
                    let v = values[*j as usize];
                    if v < *lo || v > *hi {
                        self.err(
                            "out-of-range",
                            format!(
                                "{} value {v} of dimension {j} is outside arm `{name}`'s limits [{lo}, {hi}]",
                                field.split('.').next_back().unwrap_or(field)
                            ),
                            &items[*j as usize],
                            "outside the joint limits",
                        );
                        ok = false;
                    }
                }
            }
        }
        ok.then_some(values)
    }
}
