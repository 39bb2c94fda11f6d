//! avp hardware-in-the-loop bench library.

pub mod faults;
pub mod mcu;
pub mod nuc;
