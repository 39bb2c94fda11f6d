//! avp-tests: end-to-end scenarios across the crates, in `tests/tests/`; this library is empty
//! on purpose.
