//! The command-line layer: argument parsing, progress, logging and run folders. Only this
//! crate touches clap, terminals and the file-system layout of a run.
