//! The repository's scenarios, embedded, for the tests and benches of every crate: one place
//! that names their files, instead of an `include_str!` and a local `model()` in each test
//! module. Compiled always (a cargo feature for it would build this crate, and everything above
//! it, twice: once for the README's main command and once for its test command); it is a few
//! kilobytes of text.

use crate::model::Model;
use crate::scenario::Scenario;

/// `scenarios/lab-5-robots.toml`: the paper's 5-robot lab experiment (the embedded default).
pub const LAB5: &str = include_str!("../../scenarios/lab-5-robots.toml");
/// `scenarios/lab-2-robots.toml`: the tight 2-robot merge of Fig. 5.
pub const LAB2: &str = include_str!("../../scenarios/lab-2-robots.toml");
/// `scenarios/table1-paper.toml`: 100 vehicles, paper-like Poisson traffic.
pub const TABLE1_PAPER: &str = include_str!("../../scenarios/table1-paper.toml");
/// `scenarios/table1-sparse.toml`: 100 vehicles with a 3 s minimum headway.
pub const TABLE1_SPARSE: &str = include_str!("../../scenarios/table1-sparse.toml");
/// `scenarios/crowd.toml`: 130 vehicles on a 2 km road.
pub const CROWD: &str = include_str!("../../scenarios/crowd.toml");
/// `scenarios/lab-robots.toml`: the lab's robots file (not a scenario).
pub const LAB_ROBOTS: &str = include_str!("../../scenarios/lab-robots.toml");

fn parsed(name: &str, text: &str) -> Scenario {
    Scenario::from_toml(text).unwrap_or_else(|e| panic!("scenarios/{name}.toml: {e}"))
}

/// The lab-5 scenario.
pub fn lab5() -> Scenario {
    parsed("lab-5-robots", LAB5)
}

/// The lab-5 scenario's model.
pub fn lab5_model() -> Model {
    Model::from_scenario(&lab5())
}

/// The table1-paper scenario.
pub fn table1_paper() -> Scenario {
    parsed("table1-paper", TABLE1_PAPER)
}

/// The table1-sparse scenario.
pub fn table1_sparse() -> Scenario {
    parsed("table1-sparse", TABLE1_SPARSE)
}
