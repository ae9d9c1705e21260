//! One module per subcommand: each has an `Args` (clap) and a `run`.

pub mod import_ict;
pub mod info;
pub mod pose;
pub mod subdivide;
