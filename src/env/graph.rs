//! Communication graph: not written yet.
