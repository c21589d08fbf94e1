//! `softmax` family tests (GPU vs CPU, gradient checks).

mod common;
