//! `avp`: the host controller binary.
fn main() {}
