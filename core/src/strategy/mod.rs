//! Organizing strategies as validated graphs. A strategy file (YAML, format in [`schema`])
//! holds alternative plans of verb-noun steps; loading checks it strictly and builds a
//! petgraph graph whose edges are the order dependencies, rejecting duplicate ids, edges to
//! missing steps, cycles (named), prompts outside the plugin vocabulary (with the nearest
//! known prompt), a bimanual step with one region and empty plans, each with the file and step.

pub mod schema;

use crate::{Affordance, Category, StepId};
use petgraph::graph::{DiGraph, NodeIndex};
use schema::{ArmsSpec, StrategyFile};
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fmt;
use std::path::{Path, PathBuf};

pub use schema::{ActionSpec as Action, ArmsSpec as Arms, SideSpec as Side};

/// What is wrong with a strategy file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StrategyErrorKind {
    #[error("cannot read: {0}")]
    Io(String),
    #[error("{0}")]
    Schema(String),
    #[error("duplicate step id `{0}`")]
    DuplicateStep(String),
    #[error("duplicate plan id `{0}`")]
    DuplicatePlan(String),
    #[error("plans `{0}` and `{1}` have the same preference {2}")]
    SamePreference(String, String, u32),
    #[error("comes after `{missing}`, which is not a step of plan `{plan}`")]
    MissingStep { missing: String, plan: String },
    #[error("cycle in plan `{plan}`: {}", cycle.join(" -> "))]
    Cycle { plan: String, cycle: Vec<String> },
    #[error("prompt `{prompt}` is not in the vocabulary of plugin `{plugin}`{}", suggestion.as_ref().map(|s| format!("; did you mean `{s}`?")).unwrap_or_default())]
    UnknownPrompt { prompt: String, plugin: String, suggestion: Option<String> },
    #[error("arms `both` needs 2 contact regions, got {0}")]
    BimanualOneRegion(u8),
    #[error("a single arm (`{arms}`) can take 1 contact region, got {regions}")]
    SingleArmRegions { arms: String, regions: u8 },
    #[error("regions must be 1 or 2, got {0}")]
    BadRegions(u8),
    #[error("min_confidence must be in [0, 1], got {0}")]
    BadConfidence(f32),
    #[error("plan `{0}` has no steps")]
    EmptyPlan(String),
    #[error("the strategy has no plans")]
    NoPlans,
    #[error("{0}")]
    BadId(String),
    #[error("continues `{0}` but uses other arms (`{1}` vs `{2}`)")]
    ContinuesArms(String, String, String),
    #[error("file is for category `{found}`, expected `{expected}`")]
    WrongCategory { found: String, expected: String },
}

/// A rejected strategy: the file, the step (where one is to blame) and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub struct StrategyError {
    pub file: PathBuf,
    pub step: Option<String>,
    pub kind: Box<StrategyErrorKind>,
}

impl fmt::Display for StrategyError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.step {
            Some(step) => write!(f, "{}: step `{step}`: {}", self.file.display(), self.kind),
            None => write!(f, "{}: {}", self.file.display(), self.kind),
        }
    }
}

/// One validated step.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Step {
    pub id: StepId,
    pub prompt: Affordance,
    pub arms: Arms,
    pub regions: u8,
    pub action: Action,
    pub after: Vec<StepId>,
    pub continues: Option<StepId>,
    pub optional: bool,
    pub retries: u32,
    pub min_confidence: f32,
    pub side: Option<Side>,
    pub description: Option<String>,
}

impl Step {
    /// True when both arms act.
    pub fn is_bimanual(&self) -> bool {
        self.arms == Arms::Both
    }
}

/// One validated plan, its steps in execution (topological) order.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Plan {
    pub id: String,
    pub preference: u32,
    pub description: Option<String>,
    pub steps: Vec<Step>,
    /// What the object looks like when this plan has run (the strategy's goal if it sets none).
    pub goal: Option<crate::score::Goal>,
}

impl Plan {
    /// The folds of the plan's goal (`ideal`) that each of its place and roll steps makes, in
    /// order: one fold a step, two for a step of both arms when the next two folds both move
    /// `outside` (a pair of sleeves folded in at once), none once the folds run out.
    pub fn folds_by_step(&self) -> BTreeMap<StepId, Vec<crate::score::FoldSpec>> {
        let ideal = self.goal.as_ref().map(|g| g.ideal.as_slice()).unwrap_or_default();
        let mut next = 0;
        let mut out = BTreeMap::new();
        for step in self.steps.iter().filter(|s| matches!(s.action, Action::Place | Action::Roll)) {
            let pair = step.arms == Arms::Both
                && ideal
                    .get(next..next + 2)
                    .is_some_and(|f| f.iter().all(|f| f.moving == crate::score::Moving::Outside));
            let take = if pair { 2 } else { 1 }.min(ideal.len() - next);
            out.insert(step.id.clone(), ideal[next..next + take].to_vec());
            next += take;
        }
        out
    }
}

/// A validated strategy: plans sorted by preference, and the dependency graph of all steps.
#[derive(Debug, Clone)]
pub struct Strategy {
    pub category: Category,
    pub description: Option<String>,
    pub plans: Vec<Plan>,
    pub source: PathBuf,
    graph: DiGraph<StepId, ()>,
}

impl Strategy {
    /// The dependency graph: a node per step, an edge from each step to those after it.
    pub fn graph(&self) -> &DiGraph<StepId, ()> {
        &self.graph
    }

    /// Every distinct prompt the strategy asks, sorted.
    pub fn prompts(&self) -> BTreeSet<Affordance> {
        self.plans.iter().flat_map(|p| p.steps.iter().map(|s| s.prompt.clone())).collect()
    }

    /// Reject prompts that `plugin` cannot answer, naming the nearest one it knows.
    pub fn check_vocabulary(&self, plugin: &str, vocabulary: &[Affordance]) -> Result<(), StrategyError> {
        for plan in &self.plans {
            for step in &plan.steps {
                if !vocabulary.contains(&step.prompt) {
                    return Err(StrategyError {
                        file: self.source.clone(),
                        step: Some(step.id.to_string()),
                        kind: Box::new(StrategyErrorKind::UnknownPrompt {
                            prompt: step.prompt.to_string(),
                            plugin: plugin.to_owned(),
                            suggestion: crate::vocab::nearest(
                                step.prompt.as_str(),
                                vocabulary.iter().map(|a| a.as_str()),
                            )
                            .map(str::to_owned),
                        }),
                    });
                }
            }
        }
        Ok(())
    }

    /// The graph in Graphviz dot.
    pub fn to_dot(&self) -> String {
        let mut out = format!("digraph \"{}\" {{\n  rankdir=LR;\n", self.category);
        for plan in &self.plans {
            out.push_str(&format!(
                "  subgraph \"cluster_{0}\" {{\n    label=\"plan {0} (preference {1})\";\n",
                plan.id, plan.preference
            ));
            for s in &plan.steps {
                let style = if s.optional { ", style=dashed" } else { "" };
                out.push_str(&format!(
                    "    \"{}\" [label=\"{}\\n{} / {:?} / {} region(s)\"{style}];\n",
                    s.id,
                    s.prompt,
                    arms_name(s.arms),
                    s.action,
                    s.regions
                ));
            }
            out.push_str("  }\n");
        }
        for plan in &self.plans {
            for s in &plan.steps {
                for a in &s.after {
                    out.push_str(&format!("  \"{a}\" -> \"{}\";\n", s.id));
                }
            }
        }
        out.push_str("}\n");
        out
    }

    /// The graph as a Mermaid flowchart.
    pub fn to_mermaid(&self) -> String {
        let mut out = String::from("flowchart LR\n");
        let node = |s: &StepId| s.as_str().replace('-', "_");
        for plan in &self.plans {
            out.push_str(&format!("  subgraph {}[\"plan {} (preference {})\"]\n", plan.id, plan.id, plan.preference));
            for s in &plan.steps {
                let (open, close) = if s.optional { ("([", "])") } else { ("[", "]") };
                out.push_str(&format!(
                    "    {}{open}\"{}<br/>{} / {} region(s)\"{close}\n",
                    node(&s.id),
                    s.prompt,
                    arms_name(s.arms),
                    s.regions
                ));
            }
            out.push_str("  end\n");
        }
        for plan in &self.plans {
            for s in &plan.steps {
                for a in &s.after {
                    out.push_str(&format!("  {} --> {}\n", node(a), node(&s.id)));
                }
            }
        }
        out
    }
}

/// Lower-case name of an arms choice as written in files.
pub fn arms_name(arms: Arms) -> &'static str {
    match arms {
        Arms::Left => "left",
        Arms::Right => "right",
        Arms::Both => "both",
        Arms::Either => "either",
    }
}

/// Load and validate a strategy file.
pub fn load_file(path: &Path) -> Result<Strategy, StrategyError> {
    let text = std::fs::read_to_string(path).map_err(|e| StrategyError {
        file: path.to_owned(),
        step: None,
        kind: Box::new(StrategyErrorKind::Io(e.to_string())),
    })?;
    parse(&text, path)
}

/// Parse and validate strategy text; `source` names it in errors.
pub fn parse(text: &str, source: &Path) -> Result<Strategy, StrategyError> {
    let err = |step: Option<String>, kind| StrategyError { file: source.to_owned(), step, kind: Box::new(kind) };
    crate::readers::check_text_len("the strategy file", text.len()).map_err(|r| err(None, StrategyErrorKind::Io(r)))?;
    let value: serde_yaml::Value =
        serde_yaml::from_str(text).map_err(|e| err(None, StrategyErrorKind::Schema(e.to_string())))?;
    let file: StrategyFile = serde_path_to_error::deserialize(value.clone()).map_err(|e| {
        let step = step_at_path(&value, &e.path().to_string());
        let path = e.path().to_string();
        let inner = e.into_inner().to_string();
        let msg = if path == "." { inner } else { format!("at `{path}`: {inner}") };
        err(step, StrategyErrorKind::Schema(msg))
    })?;
    validate(file, source)
}

/// For a serde path like `plans[0].steps[2].foo`, the id of that step, if it has one.
fn step_at_path(value: &serde_yaml::Value, path: &str) -> Option<String> {
    let mut parts = path.split('.');
    let plan = parts.next()?.strip_prefix("plans[")?.strip_suffix(']')?.parse::<usize>().ok()?;
    let step = parts.next()?.strip_prefix("steps[")?.strip_suffix(']')?.parse::<usize>().ok()?;
    value.get("plans")?.get(plan)?.get("steps")?.get(step)?.get("id")?.as_str().map(str::to_owned)
}

fn validate(file: StrategyFile, source: &Path) -> Result<Strategy, StrategyError> {
    let err = |step: Option<&str>, kind| StrategyError {
        file: source.to_owned(),
        step: step.map(str::to_owned),
        kind: Box::new(kind),
    };
    let category = Category::new(&file.category).map_err(|e| err(None, StrategyErrorKind::BadId(e.to_string())))?;
    if file.plans.is_empty() {
        return Err(err(None, StrategyErrorKind::NoPlans));
    }
    let default_conf = file.min_confidence.unwrap_or(0.0);
    if !(0.0..=1.0).contains(&default_conf) {
        return Err(err(None, StrategyErrorKind::BadConfidence(default_conf)));
    }

    let mut graph = DiGraph::new();
    let mut node_of: HashMap<String, NodeIndex> = HashMap::new();
    let mut plan_ids: BTreeMap<String, u32> = BTreeMap::new();
    let mut plans = Vec::new();
    for (pi, plan) in file.plans.iter().enumerate() {
        if plan_ids.contains_key(&plan.id) {
            return Err(err(None, StrategyErrorKind::DuplicatePlan(plan.id.clone())));
        }
        let preference = plan.preference.unwrap_or(pi as u32);
        if let Some((other, _)) = plan_ids.iter().find(|(_, p)| **p == preference) {
            return Err(err(None, StrategyErrorKind::SamePreference(other.clone(), plan.id.clone(), preference)));
        }
        plan_ids.insert(plan.id.clone(), preference);
        if plan.steps.is_empty() {
            return Err(err(None, StrategyErrorKind::EmptyPlan(plan.id.clone())));
        }
        // Steps of this plan, validated field by field.
        let mut steps: Vec<Step> = Vec::new();
        for s in &plan.steps {
            let at = Some(s.id.as_str());
            let id = StepId::new(&s.id).map_err(|e| err(at, StrategyErrorKind::BadId(e.to_string())))?;
            if node_of.contains_key(&s.id) {
                return Err(err(at, StrategyErrorKind::DuplicateStep(s.id.clone())));
            }
            let prompt = Affordance::new(&s.prompt).map_err(|e| err(at, StrategyErrorKind::BadId(e.to_string())))?;
            match (s.arms, s.regions) {
                (_, r) if r == 0 || r > 2 => return Err(err(at, StrategyErrorKind::BadRegions(r))),
                (ArmsSpec::Both, 1) => return Err(err(at, StrategyErrorKind::BimanualOneRegion(1))),
                (ArmsSpec::Left | ArmsSpec::Right | ArmsSpec::Either, 2) => {
                    return Err(err(
                        at,
                        StrategyErrorKind::SingleArmRegions { arms: arms_name(s.arms).to_owned(), regions: 2 },
                    ));
                }
                _ => {}
            }
            let min_confidence = s.min_confidence.unwrap_or(default_conf);
            if !(0.0..=1.0).contains(&min_confidence) {
                return Err(err(at, StrategyErrorKind::BadConfidence(min_confidence)));
            }
            let mut after: Vec<StepId> = Vec::new();
            for a in s.after.iter().chain(s.continues.iter()) {
                let a = StepId::new(a).map_err(|e| err(at, StrategyErrorKind::BadId(e.to_string())))?;
                if !after.contains(&a) {
                    after.push(a);
                }
            }
            let continues = s
                .continues
                .as_deref()
                .map(StepId::new)
                .transpose()
                .map_err(|e| err(at, StrategyErrorKind::BadId(e.to_string())))?;
            node_of.insert(s.id.clone(), graph.add_node(id.clone()));
            steps.push(Step {
                id,
                prompt,
                arms: s.arms,
                regions: s.regions,
                action: s.action,
                after,
                continues,
                optional: s.optional,
                retries: s.retries.unwrap_or(0),
                min_confidence,
                side: s.side,
                description: s.description.clone(),
            });
        }
        // Edges, only within the plan.
        for s in &steps {
            for a in &s.after {
                if !steps.iter().any(|o| &o.id == a) {
                    return Err(err(
                        Some(s.id.as_str()),
                        StrategyErrorKind::MissingStep { missing: a.to_string(), plan: plan.id.clone() },
                    ));
                }
                graph.add_edge(node_of[a.as_str()], node_of[s.id.as_str()], ());
            }
            if let Some(c) = &s.continues {
                let held = steps.iter().find(|o| &o.id == c).map(|o| o.arms);
                if let Some(held) = held
                    && held != s.arms
                    && s.arms != ArmsSpec::Either
                {
                    return Err(err(
                        Some(s.id.as_str()),
                        StrategyErrorKind::ContinuesArms(
                            c.to_string(),
                            arms_name(held).into(),
                            arms_name(s.arms).into(),
                        ),
                    ));
                }
            }
        }
        let ordered = topo_order(&steps).map_err(|cycle| {
            let first = cycle[0].clone();
            err(Some(first.as_str()), StrategyErrorKind::Cycle { plan: plan.id.clone(), cycle })
        })?;
        let goal = plan.goal.clone().or_else(|| file.goal.clone());
        if let Some(g) = &goal {
            g.validate().map_err(|e| err(None, StrategyErrorKind::Schema(format!("plan `{}`: goal: {e}", plan.id))))?;
        }
        plans.push(Plan {
            id: plan.id.clone(),
            preference,
            description: plan.description.clone(),
            steps: ordered,
            goal,
        });
    }
    plans.sort_by_key(|p| p.preference);
    tracing::debug!(category = %category, plans = plans.len(), "strategy loaded");
    Ok(Strategy { category, description: file.description, plans, source: source.to_owned(), graph })
}

/// Kahn's algorithm with ties broken by position in the file, so the order is deterministic.
/// On a cycle, returns one cycle as `a -> b -> ... -> a`.
fn topo_order(steps: &[Step]) -> Result<Vec<Step>, Vec<String>> {
    let index: HashMap<&str, usize> = steps.iter().enumerate().map(|(i, s)| (s.id.as_str(), i)).collect();
    let mut indegree: Vec<usize> = steps.iter().map(|s| s.after.len()).collect();
    let mut ready: BTreeSet<usize> = (0..steps.len()).filter(|&i| indegree[i] == 0).collect();
    let mut out = Vec::with_capacity(steps.len());
    while let Some(i) = ready.pop_first() {
        out.push(steps[i].clone());
        for (j, s) in steps.iter().enumerate() {
            if s.after.iter().any(|a| index[a.as_str()] == i) {
                indegree[j] -= 1;
                if indegree[j] == 0 {
                    ready.insert(j);
                }
            }
        }
    }
    if out.len() == steps.len() {
        return Ok(out);
    }
    // Every remaining step has a predecessor among the remaining ones: walk predecessors
    // until one repeats, which closes a cycle.
    let left: BTreeSet<usize> = (0..steps.len()).filter(|&i| indegree[i] > 0).collect();
    let mut walk = vec![*left.iter().next().unwrap_or(&0)];
    loop {
        let cur = walk[walk.len() - 1];
        let pred = steps[cur].after.iter().map(|a| index[a.as_str()]).find(|p| left.contains(p)).unwrap_or(cur);
        if let Some(pos) = walk.iter().position(|&w| w == pred) {
            let mut cycle: Vec<String> = walk[pos..].iter().rev().map(|&i| steps[i].id.to_string()).collect();
            cycle.push(cycle[0].clone());
            return Err(cycle);
        }
        walk.push(pred);
    }
}

/// The strategy files shipped with agdo, embedded in the binary: (category, YAML text).
pub const EMBEDDED: [(&str, &str); 15] = [
    ("bag", include_str!("../../../strategies/bag.yaml")),
    ("cloth_hat", include_str!("../../../strategies/cloth_hat.yaml")),
    ("cloth_sleeveless", include_str!("../../../strategies/cloth_sleeveless.yaml")),
    ("curtains", include_str!("../../../strategies/curtains.yaml")),
    ("dress", include_str!("../../../strategies/dress.yaml")),
    ("hat", include_str!("../../../strategies/hat.yaml")),
    ("long_T-shirt", include_str!("../../../strategies/long_T-shirt.yaml")),
    ("mask", include_str!("../../../strategies/mask.yaml")),
    ("pants", include_str!("../../../strategies/pants.yaml")),
    ("short_T-shirt", include_str!("../../../strategies/short_T-shirt.yaml")),
    ("shorts", include_str!("../../../strategies/shorts.yaml")),
    ("socks", include_str!("../../../strategies/socks.yaml")),
    ("tie", include_str!("../../../strategies/tie.yaml")),
    ("tissue", include_str!("../../../strategies/tissue.yaml")),
    ("towel", include_str!("../../../strategies/towel.yaml")),
];

/// Where strategies come from: a folder of `<category>.yaml` files, or the embedded set.
#[derive(Debug, Clone, Default)]
pub enum StrategySource {
    #[default]
    Embedded,
    Dir(PathBuf),
}

impl StrategySource {
    /// Categories available, sorted.
    pub fn categories(&self) -> Result<Vec<String>, StrategyError> {
        match self {
            Self::Embedded => Ok(EMBEDDED.iter().map(|(c, _)| (*c).to_owned()).collect()),
            Self::Dir(dir) => {
                let entries = std::fs::read_dir(dir).map_err(|e| StrategyError {
                    file: dir.clone(),
                    step: None,
                    kind: Box::new(StrategyErrorKind::Io(e.to_string())),
                })?;
                let mut out: Vec<String> = entries
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| p.extension().is_some_and(|x| x == "yaml" || x == "yml"))
                    .filter_map(|p| p.file_stem().and_then(|s| s.to_str()).map(str::to_owned))
                    .collect();
                out.sort();
                Ok(out)
            }
        }
    }

    /// Load the strategy of `category`, checking that the file is for that category.
    pub fn load(&self, category: &str) -> Result<Strategy, StrategyError> {
        let strategy = match self {
            Self::Embedded => {
                let source = PathBuf::from(format!("strategies/{category}.yaml"));
                let text =
                    EMBEDDED.iter().find(|(c, _)| *c == category).map(|(_, t)| *t).ok_or_else(|| StrategyError {
                        file: source.clone(),
                        step: None,
                        kind: Box::new(StrategyErrorKind::Io("no embedded strategy for this category".into())),
                    })?;
                parse(text, &source)?
            }
            Self::Dir(dir) => load_file(&dir.join(format!("{category}.yaml")))?,
        };
        if strategy.category.as_str() != category {
            return Err(StrategyError {
                file: strategy.source.clone(),
                step: None,
                kind: Box::new(StrategyErrorKind::WrongCategory {
                    found: strategy.category.to_string(),
                    expected: category.to_owned(),
                }),
            });
        }
        Ok(strategy)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse_str(yaml: &str) -> Result<Strategy, StrategyError> {
        parse(yaml, Path::new("t.yaml"))
    }

    #[test]
    fn orders_steps_topologically_with_file_order_ties() {
        let s = parse_str(
            r"
category: towel
plans:
  - id: a
    steps:
      - { id: c, prompt: place, arms: either, regions: 1, action: place, after: [b] }
      - { id: b, prompt: pick, arms: either, regions: 1, action: grasp }
      - { id: d, prompt: pick, arms: either, regions: 1, action: grasp }
",
        )
        .unwrap();
        let ids: Vec<&str> = s.plans[0].steps.iter().map(|s| s.id.as_str()).collect();
        assert_eq!(ids, ["b", "c", "d"]);
        assert_eq!(s.graph().edge_count(), 1);
    }

    #[test]
    fn names_cycle() {
        let e = parse_str(
            r"
category: towel
plans:
  - id: a
    steps:
      - { id: x, prompt: pick, arms: either, regions: 1, action: grasp, after: [z] }
      - { id: y, prompt: pick, arms: either, regions: 1, action: grasp, after: [x] }
      - { id: z, prompt: pick, arms: either, regions: 1, action: grasp, after: [y] }
",
        )
        .unwrap_err();
        match *e.kind {
            StrategyErrorKind::Cycle { cycle, .. } => {
                assert_eq!(cycle.len(), 4);
                assert_eq!(cycle.first(), cycle.last());
            }
            other => panic!("expected cycle, got {other:?}"),
        }
    }

    #[test]
    fn embedded_strategies_all_load() {
        let src = StrategySource::Embedded;
        for c in src.categories().unwrap() {
            let s = src.load(&c).unwrap();
            s.check_vocabulary("agddo15", &crate::vocab::agddo15_affordances()).unwrap();
        }
    }

    #[test]
    fn each_place_step_makes_the_folds_of_its_turn() {
        let src = StrategySource::Embedded;
        let names = |s: &Strategy, plan: &str, step: &str| -> Vec<String> {
            let p = s.plans.iter().find(|p| p.id == plan).unwrap();
            let folds = p.folds_by_step();
            folds[&StepId::new(step).unwrap()]
                .iter()
                .map(|f| format!("{}:{:?}", f.line.clone().unwrap_or_default(), f.moving))
                .collect()
        };
        let shirt = src.load("long_T-shirt").unwrap();
        // Both sleeves in one step, then the body in half.
        assert_eq!(
            names(&shirt, "sleeves_then_half", "sleeves_to_center"),
            ["right_side:Outside", "left_side:Outside"]
        );
        assert_eq!(names(&shirt, "sleeves_then_half", "shoulders_to_hem"), ["horizontal_centre:Top"]);
        // The fallback folds the body first; its optional sleeve step has no fold left.
        assert_eq!(names(&shirt, "half_first", "shoulders_to_hem_b"), ["horizontal_centre:Top"]);
        assert!(names(&shirt, "half_first", "sleeve_to_center_b").is_empty());
        let towel = src.load("towel").unwrap();
        assert_eq!(names(&towel, "quarter_fold", "place_left"), ["vertical_centre:Right"]);
        assert_eq!(names(&towel, "quarter_fold", "place_bottom"), ["horizontal_centre:Top"]);
    }
}
