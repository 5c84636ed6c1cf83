//! Evaluation: the Table 1 metrics per pair and their aggregation, for the learned method
//! and the classical baselines (`register::baseline`) alike.

pub mod metrics;
pub mod run;
pub mod summary;
