//! How it is measured: the reference ray caster, the baselines the paper improves on, and
//! image metrics. Nothing in the fast path depends on this module.

pub mod baseline;
pub mod bench;
pub mod chart;
pub mod metrics;
pub mod reference;
