//! Registration of one pair: the learned method from its per-pixel descriptors (reference
//! spec 4 and 5: ratio-test correspondences, then randomised weighted Procrustes), and the
//! classical methods beside it (`baseline`: ICP, point-to-plane ICP, FPFH), all on the one
//! RANSAC loop of `ransac`.

pub mod baseline;
pub mod cloud;
pub mod correspondences;
pub mod diff;
pub mod fpfh;
pub mod icp;
pub mod knn;
pub mod normals;
pub mod procrustes;
pub mod ransac;
#[cfg(test)]
mod test_scene;

use crate::geom::Pose;

/// Matches between two views: pixel indices into view 0 and view 1 with their ratio weights;
/// the first k from the view0->view1 direction, then k from view1->view0.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Matches {
    pub idx0: Vec<u32>,
    pub idx1: Vec<u32>,
    pub weight: Vec<f32>,
}

/// Per pixel: whether it has depth (pixel points of holes are (0, 0, 0)); the masks the
/// correspondences take.
pub fn depth_mask(pixels: &[[f32; 3]]) -> Vec<bool> {
    pixels.iter().map(|p| p[2] != 0.0).collect()
}

/// The pixel points of matched indices, in f64 for the pose fit.
pub fn matched_points(pixels: &[[f32; 3]], idx: &[u32]) -> Vec<[f64; 3]> {
    idx.iter().map(|&i| pixels[i as usize].map(f64::from)).collect()
}

/// A registration result.
#[derive(Clone, Debug, PartialEq)]
pub struct Estimate {
    /// Maps view-0 points to view 1.
    pub rt: Pose,
    /// Which hypothesis was selected.
    pub best_hypothesis: usize,
    /// Its score (lower is better), after refinement if any.
    pub score: f64,
}

/// What a registration method returns, and eval tables keep beside the errors.
#[derive(Clone, Debug, PartialEq)]
pub struct Registration {
    /// Estimate mapping the source view into the destination's frame.
    pub rt: Pose,
    /// The method's own loop count: ICP updates, FPFH's RANSAC hypotheses (0 for none).
    pub iterations: usize,
    /// Fraction of source points with a destination point within ICP's correspondence
    /// distance, at `rt`.
    pub fitness: f64,
    /// RMSE (m) of those pairs at `rt`.
    pub inlier_rmse: f64,
}
