//! avp host controller library: what the `avp` binary is made of.
