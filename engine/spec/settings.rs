//! The types of stage settings: `defaults`, policies, faults, confirmations, the gate, the
//! completion mode and the inference mode.

use super::*;

/// The stage settings, declared once (`stage_settings!` below): the list makes [`Defaults`]
/// (the task's `defaults`, each setting with its value where the file leaves it unset, or
/// none), [`Settings`] (a group's `defaults` and a subtask's own, each optional, falling back
/// outwards), [`Settings::NAMES`] (the field names the converter accepts) and
/// [`Defaults::with`]. A setting written `name: T = value` is a `T` in [`Defaults`]; one
/// written `name: T` an `Option<T>` there.
macro_rules! stage_settings {
    // Each setting in turn, its fields added to both structs' and the functions' lists.
    (@next [$($d:tt)*] [$($s:tt)*] [$($def:tt)*] [$($with:tt)*] [$($names:tt)*]
        $(#[doc = $doc:literal])*
        $(#[schemars($($schema:tt)*)])?
        $name:ident: $ty:ty = $default:expr;
        $($rest:tt)*
    ) => {
        stage_settings!(@next
            [$($d)* $(#[doc = $doc])* $(#[schemars($($schema)*)])? pub $name: $ty,]
            [$($s)* $(#[doc = $doc])* $(#[schemars($($schema)*)])?
                #[serde(default, skip_serializing_if = "Option::is_none")] pub $name: Option<$ty>,]
            [$($def)* $name: $default,]
            [$($with)* ($name unwrap_or)]
            [$($names)* stringify!($name),]
            $($rest)*
        );
    };
    (@next [$($d:tt)*] [$($s:tt)*] [$($def:tt)*] [$($with:tt)*] [$($names:tt)*]
        $(#[doc = $doc:literal])*
        $(#[schemars($($schema:tt)*)])?
        $name:ident: $ty:ty;
        $($rest:tt)*
    ) => {
        stage_settings!(@next
            [$($d)* $(#[doc = $doc])* $(#[schemars($($schema)*)])?
                #[serde(skip_serializing_if = "Option::is_none")] pub $name: Option<$ty>,]
            [$($s)* $(#[doc = $doc])* $(#[schemars($($schema)*)])?
                #[serde(default, skip_serializing_if = "Option::is_none")] pub $name: Option<$ty>,]
            [$($def)* $name: None,]
            [$($with)* ($name or)]
            [$($names)* stringify!($name),]
            $($rest)*
        );
    };
    (@next [$($d:tt)*] [$($s:tt)*] [$($def:tt)*] [$(($with:ident $how:ident))*] [$($names:tt)*]) => {
        /// Stage settings. Each can be overridden per subtask.
        #[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
        // A setting the file leaves out has its value of `Defaults::default()`.
        #[serde(default, deny_unknown_fields)]
        pub struct Defaults {
            $($d)*
        }

        /// The stage settings a group's `defaults` may set; each one falls back outwards.
        #[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
        #[serde(deny_unknown_fields)]
        pub struct Settings {
            $($s)*
        }

        impl Settings {
            /// The settings' field names, in order.
            pub const NAMES: &[&str] = &[$($names)*];
            /// No setting set.
            pub const EMPTY: Settings = Settings { $($with: None,)* };
        }

        impl Default for Defaults {
            fn default() -> Self {
                Defaults { $($def)* }
            }
        }

        impl Defaults {
            /// These defaults with each setting `over` sets in its place.
            pub fn with(self, over: Settings) -> Defaults {
                Defaults { $($with: over.$with.$how(self.$with),)* }
            }
        }
    };
    ($($settings:tt)*) => {
        stage_settings!(@next [] [] [] [] [] $($settings)*);
    };
}

stage_settings! {
    /// Completion threshold τ: the stage is complete when the VLA's `p` falls below it.
    #[schemars(range(min = 0.0, max = 1.0))]
    threshold: f64 = 0.2;
    /// Inferences in a row with `p < threshold` needed to complete a stage (1: the first one).
    #[schemars(range(min = 1, max = 100))]
    debounce: u32 = 1;
    /// What the robot does on a *hold*, a reply whose low `p` does not complete the stage yet
    /// (`debounce`, or an evidence gate short of its boundary): `still` (the default: its chunk
    /// is not executed) or `work` (it is, so that the replies that confirm the low `p` see the
    /// work go on; a detector's `p` of a scene that stands still does not change).
    hold: Hold;
    /// Seconds a stage runs before the completion gate may fire.
    #[schemars(range(min = 0.0))]
    min_stage_time_s: f64 = 0.0;
    /// Seconds after which a stage times out.
    #[schemars(range(min = 0.001))]
    timeout_s: f64 = 60.0;
    /// Actions of each returned chunk that are executed before the next inference.
    #[schemars(range(min = 1, max = 10000))]
    actions_per_chunk: u32 = 25;
    /// How inference is scheduled: `synchronous` (infer, then execute the chunk's first
    /// `actions_per_chunk` actions) or `pipelined` (the next inference is already asked while
    /// the chunk executes, so `p` is checked several times per chunk).
    inference: Inference = Inference::default();
    /// What to do when a stage times out.
    on_timeout: Policy = Policy::default();
    /// What to do when a stage fails (the VLA or the robot reports an error, or the VLA's faults
    /// reached their limit).
    on_failure: Policy = Policy::default();
    /// How VLA faults (no reply, late or malformed replies) are handled within a stage.
    faults: Faults = Faults::default();
    /// A completion head (safetensors, `weight` of shape `[1024]` and `bias`), relative to the
    /// task file: when a reply carries `features`, the engine computes `p = sigmoid(W·F + b)`
    /// with it.
    head: String;
    /// A completion detector (safetensors, `seqrun head fit --detector` writes one), relative
    /// to the task file: the engine computes `p` from each observation it sends the VLA (the
    /// cameras and the state), for VLAs whose replies carry no `p`; where a reply has one too,
    /// the detector gates and the reply's is kept.
    detector: String;
    /// How a stage completes when not by `p`: `{budget_s: S}` completes it after S seconds,
    /// whatever `p` says (naive chaining, the baseline of a VLA without a completion head).
    completion: Completion;
    /// How the completion gate weighs `p`: `{kind: threshold}` (the default: `threshold` and
    /// `debounce`) or `{kind: evidence, early: 0.001, progress: [...], done: [...]}`.
    gate: GateSpec;
    /// `confirm: operator`: at completion the robot stops and goes home, and the run waits
    /// for the operator's `confirm` (go on) or `reject` (the stage again).
    confirm: ConfirmBy;
    /// Seconds a confirmation waits for the operator [default: 60].
    #[schemars(range(min = 0.0))]
    confirm_timeout_s: f64;
    /// What a confirmation does when no operator answers in time [default: abort].
    if_no_operator: IfNoOperator;
}

/// A subtask's own settings, kept only where it sets one: most stages of a large file set none,
/// and an empty [`Settings`] takes 344 bytes. It reads as the [`Settings`] it holds (or
/// [`Settings::EMPTY`]); a write makes room for them first. Its serialized form and schema are
/// those of [`Settings`].
#[derive(Debug, Clone, Default)]
pub struct OwnSettings(Option<Box<Settings>>);

/// By the settings they read as: none kept equals an empty one kept.
impl PartialEq for OwnSettings {
    fn eq(&self, other: &Self) -> bool {
        **self == **other
    }
}

impl From<Settings> for OwnSettings {
    fn from(s: Settings) -> Self {
        OwnSettings((s != Settings::EMPTY).then(|| Box::new(s)))
    }
}

impl std::ops::Deref for OwnSettings {
    type Target = Settings;
    fn deref(&self) -> &Settings {
        self.0.as_deref().unwrap_or(&Settings::EMPTY)
    }
}

impl std::ops::DerefMut for OwnSettings {
    fn deref_mut(&mut self) -> &mut Settings {
        self.0.get_or_insert_with(|| Box::new(Settings::EMPTY))
    }
}

impl Serialize for OwnSettings {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        Settings::serialize(self, s)
    }
}

impl<'de> Deserialize<'de> for OwnSettings {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        Settings::deserialize(d).map(OwnSettings::from)
    }
}

impl JsonSchema for OwnSettings {
    fn schema_name() -> std::borrow::Cow<'static, str> {
        Settings::schema_name()
    }
    fn schema_id() -> std::borrow::Cow<'static, str> {
        Settings::schema_id()
    }
    fn json_schema(g: &mut schemars::SchemaGenerator) -> schemars::Schema {
        Settings::json_schema(g)
    }
    fn inline_schema() -> bool {
        Settings::inline_schema()
    }
}

/// How a stage decides that it is complete from `p`: by `threshold` (the default: `p <
/// threshold` for `debounce` replies in a row) or by the `evidence` the replies accumulate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum GateSpec {
    /// `threshold` and `debounce`, as they are set.
    Threshold,
    /// A CUSUM of log-likelihood ratios of `p`: complete once the evidence that the work is
    /// done outweighs the chance of an early transition (`early`).
    Evidence(EvidenceGate),
}

/// Who must confirm a stage's completion (or a rule's choice) before the run goes on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ConfirmBy {
    /// The operator: `confirm` goes on, `reject` runs the stage again from home.
    Operator,
}

/// What a confirmation does when no operator answered within `confirm_timeout_s`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum IfNoOperator {
    /// Go on as if confirmed.
    Proceed,
    /// Keep waiting, without a time limit (only where an operator can answer: a run with no
    /// operator channel ends `aborted` instead).
    Hold,
    /// End the run `aborted` (the default: an unattended run never waits for ever, and never
    /// goes on unchecked).
    #[default]
    Abort,
}

/// The evidence gate. The model: in each phase (work in progress, work done) the replies' `p`
/// are independent draws from that phase's histogram (`progress`, `done`: weights of equal
/// bins over [0, 1], as `seqrun sweep --fit-gate` estimates them from traces). Each reply adds
/// `ln(done[b] / progress[b])` of its bin `b` to a sum that never goes below 0 (CUSUM); the
/// stage completes when the sum reaches `ln(horizon / early)`, which bounds the probability
/// of completing within `horizon` replies of work in progress by `early` (Lorden). A reply
/// whose own evidence says done (a positive term) but leaves the sum below the boundary is a
/// hold: its chunk is not executed. With `onset` (and `parts`) the decision is a change-point
/// detector's instead (see `crate::exec::gate::Onset`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct EvidenceGate {
    /// Largest probability that a stage is left while its work is in progress.
    #[schemars(range(min = 0.0, max = 0.5))]
    pub early: f64,
    /// Replies a stage may see while its work is in progress, for the boundary [default: 500].
    #[serde(default = "default_horizon")]
    #[schemars(range(min = 1, max = 1000000))]
    pub horizon: u32,
    /// Histogram of `p` while the work is in progress: weights of equal bins over [0, 1].
    #[schemars(length(min = 2, max = 200))]
    pub progress: Vec<f64>,
    /// Histogram of `p` once the work is done, over the same bins.
    #[schemars(length(min = 2, max = 200))]
    pub done: Vec<f64>,
    /// When the work gets done: weights of the number of replies of work in progress before
    /// the first done one (0, 1, 2, ...; the last weight: that many or more). With it the gate
    /// is a change-point detector (see [`crate::exec::gate::Onset`]): the stage completes when
    /// the posterior probability that its work is still in progress is at most `early`, and
    /// `horizon` is not used.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    #[schemars(length(min = 2, max = 100000))]
    pub onset: Vec<f64>,
    /// With `onset`: histograms of `p` in equal parts of the work before done (a reply `n`
    /// of an attempt whose first done reply is `D` is in part `n * parts / D`), over the bins
    /// of `done`. Without it every reply of work in progress is drawn from `progress`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    #[schemars(length(min = 1, max = 100))]
    pub parts: Vec<Vec<f64>>,
}

pub(super) fn one() -> u32 {
    1
}

pub(super) fn default_horizon() -> u32 {
    500
}

/// A stage that completes on a fixed time budget instead of `p`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Completion {
    /// Seconds of the stage after which it completes.
    #[schemars(range(min = 0.001))]
    pub budget_s: f64,
}

/// Handling of VLA faults within a stage. Unset fields fall back to `defaults.faults`, then to
/// the built-in values. On each fault the robot is stopped at once and the VLA is asked again
/// after a backoff that doubles from `backoff_s` up to `backoff_max_s`; after
/// `max_consecutive` faults in a row, `on_limit` applies.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Faults {
    /// Seconds to wait for a VLA reply [default: 5]; a later reply is ignored and counted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 0.001))]
    pub reply_timeout_s: Option<f64>,
    /// Faults in a row that reach the limit [default: 3].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 1, max = 1000))]
    pub max_consecutive: Option<u32>,
    /// First wait before asking again, in seconds [default: 0.2].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 0.0))]
    pub backoff_s: Option<f64>,
    /// Longest wait between two attempts, in seconds [default: 2].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 0.0))]
    pub backoff_max_s: Option<f64>,
    /// At the limit: `abort` fails the stage (then `on_failure` applies: by default the run
    /// aborts with the robot sent home); `hold` keeps the robot still where it is and keeps
    /// asking at the longest backoff until the VLA answers, the stage times out, or the
    /// operator stops the run [default: abort].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub on_limit: Option<OnLimit>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum OnLimit {
    #[default]
    Abort,
    Hold,
}

impl Faults {
    /// `self` where set, else `other`.
    pub fn or(self, other: Faults) -> Faults {
        Faults {
            reply_timeout_s: self.reply_timeout_s.or(other.reply_timeout_s),
            max_consecutive: self.max_consecutive.or(other.max_consecutive),
            backoff_s: self.backoff_s.or(other.backoff_s),
            backoff_max_s: self.backoff_max_s.or(other.backoff_max_s),
            on_limit: self.on_limit.or(other.on_limit),
        }
    }
}

/// What the robot does on a hold (`hold`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Hold {
    /// The chunk is not executed: the robot stands still while the low `p` is confirmed, since
    /// the model believes the subtask is done (the paper's behaviour).
    #[default]
    Still,
    /// The chunk is executed as on a reply that passes the gate: the work goes on while the
    /// low `p` is confirmed, and the confirming replies see it (what a detector needs, whose
    /// `p` of a scene that stands still is the same).
    Work,
}

/// How a stage schedules its inferences.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Inference {
    /// Observe, infer, execute the chunk's first `actions_per_chunk` actions, repeat: the robot
    /// waits during each inference and `p` is checked once per chunk.
    #[default]
    Synchronous,
    /// One inference is always in flight, asked with a fresh observation while the chunk
    /// executes: each reply's `p` is checked as it arrives, a low `p` stops the robot in the
    /// middle of a chunk, and a chunk that passes the gate replaces the one executing (from the
    /// action that matches the time elapsed since its observation).
    Pipelined,
}

/// What happens when a stage times out or fails: `abort`, `skip`, or `{retry: N, then: abort|skip}`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(untagged)]
pub enum Policy {
    /// `abort` ends the run (robot stopped and sent home); `skip` goes on with the next stage.
    Final(FinalPolicy),
    /// Run the stage again from home, up to `retry` more times; then apply `then`.
    Retry(RetryPolicy),
}

impl Default for Policy {
    fn default() -> Self {
        Policy::Final(FinalPolicy::Abort)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum FinalPolicy {
    #[default]
    Abort,
    Skip,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RetryPolicy {
    /// How many more attempts after the first.
    #[schemars(range(min = 1, max = 100))]
    pub retry: u32,
    /// What to do when the retries are used up.
    #[serde(default)]
    pub then: FinalPolicy,
}
