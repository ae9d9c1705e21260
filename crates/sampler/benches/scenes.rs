//! Scene sampling benchmark (filled in with the scene module).

fn main() {}
