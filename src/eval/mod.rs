//! Evaluation: the Table 1 metrics per pair, their aggregation, and the classical
//! registration baselines scored beside the model.

pub mod baselines;
pub mod cloud;
pub mod metrics;
pub mod run;
pub mod summary;
