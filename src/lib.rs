//! mbf-pipe: an offline batch pipeline reproducing PointMBF (ICCV 2023).
//! One module per stage; pure computation apart from I/O.
//!
//! The modules in dependency order: each uses only modules above it (tests/module_order.rs),
//! so the list reads as the pipeline's layers (rustfmt.toml keeps the order).

// Foundations, used throughout.
pub mod error;
pub mod geom;
pub mod rng;
pub mod image;
mod cpu;
pub mod alloc;
pub mod progress;
pub mod dist;
// Data: files, frames, synthetic scenes, view pairs and the prepared shards.
pub mod io;
pub mod ingest;
pub mod depth;
pub mod synth;
pub mod pairs;
pub mod prep;
// The network and what it is trained and evaluated with.
pub mod kernels;
pub mod model;
pub mod register;
pub mod render;
pub mod parity;
pub mod train;
pub mod eval;
pub mod report;
pub mod bench;
pub mod pipeline;
