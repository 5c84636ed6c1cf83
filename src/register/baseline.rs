//! The classical registration methods of Table 1 (ICP, FPFH + RANSAC) on the two views' pixel
//! points, holes removed, beside the learned method. Every result maps view-0 coordinates
//! into view 1.

use crate::geom::Pose;

use super::fpfh::{fpfh_ransac, FpfhConfig};
use super::icp::{self, icp_point_to_plane, icp_point_to_point, IcpConfig};
use super::Registration;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Baseline {
    /// No motion: the floor any method should beat.
    Identity,
    /// The ground truth itself: the ceiling (and a check of the metrics).
    Gt,
    /// Point-to-point ICP from identity.
    Icp,
    /// Point-to-plane ICP from identity.
    IcpPlane,
    /// FPFH features + RANSAC, refined by point-to-plane ICP.
    Fpfh,
}

impl Baseline {
    /// The view0->view1 estimate from `src` (view 0) and `dst` (view 1) with default
    /// parameters. The ICP variants start from identity: test pairs are 20 frames apart, so
    /// the views are close. `seed` drives FPFH's RANSAC only.
    pub fn register(&self, src: &[[f32; 3]], dst: &[[f32; 3]], gt: &Pose, seed: u64) -> Registration {
        let icp = IcpConfig::default();
        match self {
            Baseline::Identity => icp::evaluate(src, dst, &Pose::identity(), &icp),
            Baseline::Gt => icp::evaluate(src, dst, gt, &icp),
            Baseline::Icp => icp_point_to_point(src, dst, &Pose::identity(), &icp),
            Baseline::IcpPlane => icp_point_to_plane(src, dst, &Pose::identity(), &icp),
            Baseline::Fpfh => fpfh_ransac(src, dst, &FpfhConfig::default(), seed),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_scene;
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn identity_and_gt_baselines() {
        let gt = test_scene::pose(Vector3::y(), 10.0, Vector3::new(0.1, 0.0, 0.0));
        assert_eq!(Baseline::Identity.register(&[], &[], &gt, 0).rt, Pose::identity());
        assert_eq!(Baseline::Gt.register(&[], &[], &gt, 0).rt, gt);
        // The ground truth of a real pair fits: most source points land on the destination.
        let (src, dst) = test_scene::pair(&gt, 3);
        let r = Baseline::Gt.register(&src, &dst, &gt, 0);
        let id = Baseline::Identity.register(&src, &dst, &gt, 0);
        assert!(r.fitness > 0.5 && r.inlier_rmse < 0.03 && r.iterations == 0, "{r:?}");
        assert!(id.fitness < r.fitness, "{id:?} against {r:?}");
    }
}
