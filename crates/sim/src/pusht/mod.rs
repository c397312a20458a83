//! PushT: push a T-shaped block onto a goal pose with a disk agent (REFERENCE.md section 2).

pub mod geometry;
