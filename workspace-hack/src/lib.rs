//! Nothing but dependencies: see Cargo.toml. It unifies the features of shared crates between
//! the README's two commands, so that each builds what the other built.
