//! avp policy networks (placeholder).
