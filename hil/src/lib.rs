//! avp hardware-in-the-loop bench library.
