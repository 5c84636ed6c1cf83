//! prepare: network inputs computed once per frame (pyramids, point levels, neighbour
//! and cross-modal tables) and written to Parquet shards that train and eval read.

pub mod frame;
pub mod grid;
pub mod neighbors;
pub mod pyramid;
pub mod reader;
pub mod resize;
pub mod run;
pub mod shard;
