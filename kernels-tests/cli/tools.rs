//! `bench`, `plot` and `render` given bad arguments.

#[allow(unused_imports)]
use super::{cli, fails_with, repo, tmp};
