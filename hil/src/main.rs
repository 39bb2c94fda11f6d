//! `avp-hil`: the test bench binary.
fn main() {}
