//! The networks of DESIGN §2–§3, composed from the engine's kernels on either backend.

pub mod actor;
pub mod baselines;
pub mod critic;
pub mod init;
