//! One run: who takes part and how each role is built, what each measured, and what that
//! becomes: the report and the run folder.
//!
//! Every driver of a run (the in-memory bus, the role processes, the launcher, a host agent,
//! replay, `mergebed report` over figures gathered by hand) starts and ends here:
//! - [`spec`]: the run's members and their roles, built in one place ([`spec::RunSpec`]);
//! - [`figures`]: what one process of a run measured (its role's figures and its driver's counts);
//! - [`truth`]: the ground truth merged over the run's plants;
//! - [`assemble`]: a set of figures to one report;
//! - [`output`]: the run folder (report, summary, CSV files); [`plots`]: its plots;
//! - [`margins`]: the Fig. 5 margin plot, true and as measured.
//!
//! No runtime and no network: this crate computes and writes files.

pub mod assemble;
pub mod figures;
pub mod margins;
pub mod output;
pub mod plots;
pub mod spec;
pub mod truth;
