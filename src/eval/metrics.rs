//! Per-pair errors of the Table 1 protocol (reference spec 8).

use crate::geom::{nearest_rotation, rigid_inverse, rotation_angle, Pose};
use crate::prep::pyramid::filter_holes;
use nalgebra::Matrix3;

use crate::register::cloud::{transform_points, NnIndex};

/// Errors of one predicted view0->view1 transform against the ground truth.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PairMetrics {
    pub rot_err_deg: f64,
    pub trans_err_cm: f64,
    /// The paper's chamfer unit, see [`chamfer`].
    pub chamfer: f64,
    /// The metric the paper's "mm" label suggests, see [`chamfer_mm`].
    pub chamfer_mm: f64,
}

/// How the rotation error is measured.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RotationError {
    /// Both rotations projected onto SO(3), the angle by atan2: a ground truth from slightly
    /// non-rigid poses scores 0 against itself.
    #[default]
    Projected,
    /// The reference's arccos((tr(R_pred R_gtᵀ) − 1) / 2) on the matrices as they are, which
    /// gives a 1e-4 scale error about 1.4° of error on its own.
    Reference,
}

impl PairMetrics {
    /// `points0`, `points1`: each view's pixel points in its own camera frame, holes (0,0,0)
    /// included; `pred`, `gt`: view0->view1 transforms.
    /// A pair that could not be registered: NaN, which no accuracy threshold accepts.
    pub fn failed() -> Self {
        PairMetrics { rot_err_deg: f64::NAN, trans_err_cm: f64::NAN, chamfer: f64::NAN, chamfer_mm: f64::NAN }
    }

    pub fn new(points0: &[[f32; 3]], points1: &[[f32; 3]], pred: &Pose, gt: &Pose, rot: RotationError) -> Self {
        PairMetrics {
            rot_err_deg: match rot {
                RotationError::Projected => rotation_error_deg(pred, gt),
                RotationError::Reference => reference_rotation_error_deg(pred, gt),
            },
            trans_err_cm: translation_error_cm(pred, gt),
            chamfer: chamfer(points0, points1, pred, gt),
            chamfer_mm: chamfer_mm(points0, points1, pred, gt),
        }
    }
}

fn rotation_of(p: &Pose) -> Matrix3<f64> {
    p.fixed_view::<3, 3>(0, 0).into_owned()
}

/// Geodesic angle between the nearest rotations of the two, degrees.
pub fn rotation_error_deg(pred: &Pose, gt: &Pose) -> f64 {
    let r = nearest_rotation(&rotation_of(pred)) * nearest_rotation(&rotation_of(gt)).transpose();
    rotation_angle(&r).to_degrees()
}

/// The reference's angle (pytorch3d `so3_relative_angle`) on the matrices as given, degrees.
pub fn reference_rotation_error_deg(pred: &Pose, gt: &Pose) -> f64 {
    let r = rotation_of(pred) * rotation_of(gt).transpose();
    ((r.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees()
}

/// 100·‖t_pred − t_gt‖ of the view0->view1 transforms (not the camera-centre distance).
pub fn translation_error_cm(pred: &Pose, gt: &Pose) -> f64 {
    100.0 * (pred.fixed_view::<3, 1>(0, 3) - gt.fixed_view::<3, 1>(0, 3)).norm()
}

/// The paper's chamfer value, computed as the released code does: the predicted cloud is
/// [view-0 points ; view-1 points mapped into frame 0 with inv(pred)], the GT cloud the same
/// with inv(gt), all 2N pixel points with holes included (a view-1 hole lands on camera 1's
/// centre). Value = 1000 × (mean over predicted points of the squared distance to the nearest
/// GT point + the same from GT to predicted), i.e. units of 10⁻³ m², labelled "mm" in the paper.
pub fn chamfer(points0: &[[f32; 3]], points1: &[[f32; 3]], pred: &Pose, gt: &Pose) -> f64 {
    let (pred_sq, gt_sq) = view1_sq_distances(points0, points1, pred, gt);
    let n = (points0.len() + points1.len()) as f64;
    1000.0 * (pred_sq.iter().map(|&d| d as f64).sum::<f64>() + gt_sq.iter().map(|&d| d as f64).sum::<f64>()) / n
}

/// What the paper's "mm" label promises: the mean symmetric nearest-neighbour distance in
/// millimetres between the two clouds of [`chamfer`], holes excluded (the reference's
/// `filter_holes`: a point with any zero coordinate is a hole):
/// 1000 · ½ · (mean over predicted points of the distance to the nearest GT point + the same
/// from GT to predicted). NaN when neither view has a valid point.
pub fn chamfer_mm(points0: &[[f32; 3]], points1: &[[f32; 3]], pred: &Pose, gt: &Pose) -> f64 {
    let (valid0, valid1) = (filter_holes(points0), filter_holes(points1));
    let (pred_sq, gt_sq) = view1_sq_distances(&valid0, &valid1, pred, gt);
    let n = (valid0.len() + valid1.len()) as f64;
    let sum = |sq: &[f32]| sq.iter().map(|&d| (d as f64).sqrt()).sum::<f64>();
    1000.0 * 0.5 * (sum(&pred_sq) + sum(&gt_sq)) / n
}

/// Squared nearest-neighbour distances of the view-1 block of each cloud to the other cloud.
/// The view-0 blocks are bit-identical, so every view-0 point's distance is exactly 0 and
/// only view-1 points need querying; the trees still hold both blocks, as a view-1 point's
/// nearest neighbour may be a view-0 point.
fn view1_sq_distances(points0: &[[f32; 3]], points1: &[[f32; 3]], pred: &Pose, gt: &Pose) -> (Vec<f32>, Vec<f32>) {
    let pred1 = transform_points(&rigid_inverse(pred), points1);
    let gt1 = transform_points(&rigid_inverse(gt), points1);
    let cloud = |block1: &[[f32; 3]]| NnIndex::new(&[points0, block1].concat());
    let (Some(pred_cloud), Some(gt_cloud)) = (cloud(&pred1), cloud(&gt1)) else {
        return (Vec::new(), Vec::new());
    };
    let sq =
        |queries: &[[f32; 3]], index: &NnIndex<3>| index.nearest_all(queries).into_iter().map(|(_, d)| d).collect();
    (sq(&pred1, &gt_cloud), sq(&gt1, &pred_cloud))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::axis_angle_pose as pose;
    use crate::geom::tests::scaled;
    use nalgebra::Vector3;

    #[test]
    fn rotation_and_translation_errors_on_hand_made_cases() {
        let id = Pose::identity();
        let rz90 = pose(Vector3::z(), 90.0, Vector3::zeros());
        assert!((rotation_error_deg(&rz90, &id) - 90.0).abs() < 1e-9);
        assert_eq!(rotation_error_deg(&id, &id), 0.0);
        assert!((rotation_error_deg(&pose(Vector3::x(), 180.0, Vector3::zeros()), &id) - 180.0).abs() < 1e-6);
        // Relative: the same 30° offset on top of any common rotation.
        let base = pose(Vector3::new(1.0, 2.0, -0.5), 70.0, Vector3::zeros());
        let off = pose(Vector3::new(-0.3, 0.2, 1.0), 30.0, Vector3::zeros());
        assert!((rotation_error_deg(&(off * base), &base) - 30.0).abs() < 1e-9);

        let a = pose(Vector3::z(), 10.0, Vector3::new(1.0, 2.0, 3.0));
        let b = pose(Vector3::x(), 40.0, Vector3::new(4.0, 6.0, 3.0));
        assert!((translation_error_cm(&a, &b) - 500.0).abs() < 1e-9);
        assert_eq!(translation_error_cm(&a, &a), 0.0);
    }

    #[test]
    fn slightly_non_rigid_poses_give_the_ground_truth_no_error() {
        // Camera-to-world poses whose rotations are scaled by 1 - 1e-4, as 7-Scenes' are.
        let ra = pose(Vector3::new(0.3, 1.0, -0.2), 25.0, Vector3::new(0.5, 0.1, 1.2));
        let rb = pose(Vector3::new(-0.1, 0.8, 0.4), 10.0, Vector3::new(0.2, 0.3, 1.0));
        let (pa, pb) = (scaled(&ra, -1e-4), scaled(&rb, -1e-4));
        let gt = crate::geom::relative_pose(&pa, &pb);
        let motion = rotation_angle(&rotation_of(&crate::geom::relative_pose(&ra, &rb))).to_degrees();
        assert!(motion > 10.0);
        assert!(rotation_error_deg(&gt, &gt) < 1e-9);
        assert!((rotation_error_deg(&Pose::identity(), &gt) - motion).abs() < 1e-9);
        assert!(
            (translation_error_cm(&Pose::identity(), &gt) - 100.0 * gt.fixed_view::<3, 1>(0, 3).norm()).abs() < 1e-12
        );
        // The reference's formula on a rotation 1e-4 short of rigid: about 1 degree from
        // nothing (arccos(1 - 1.5e-4)), the floor every method's error carried.
        let floor = reference_rotation_error_deg(&scaled(&gt, -1e-4), &gt);
        assert!((floor - (1.0f64 - 1.5e-4).acos().to_degrees()).abs() < 1e-3, "{floor}");
        assert!(rotation_error_deg(&scaled(&gt, -1e-4), &gt) < 1e-9);
    }

    #[test]
    fn chamfer_is_zero_for_a_perfect_prediction() {
        let mut rng = crate::rng::Rng::new(1);
        let mut pts = || -> Vec<[f32; 3]> {
            (0..400)
                .map(|i| {
                    if i % 9 == 0 {
                        [0.0; 3]
                    } else {
                        [rng.uniform() as f32, rng.uniform() as f32, 1.0 + rng.uniform() as f32]
                    }
                })
                .collect()
        };
        let (p0, p1) = (pts(), pts());
        let gt = pose(Vector3::new(0.1, 1.0, 0.2), 12.0, Vector3::new(0.1, -0.2, 0.05));
        let m = PairMetrics::new(&p0, &p1, &gt, &gt, RotationError::Projected);
        assert_eq!((m.rot_err_deg, m.trans_err_cm, m.chamfer, m.chamfer_mm), (0.0, 0.0, 0.0, 0.0));
    }

    #[test]
    fn chamfer_hand_computed_with_holes() {
        // View 0: one point and a hole; view 1: one point and a hole; gt = identity, pred a pure
        // translation by (0,0,-1) (so inv(pred) moves view-1 points by (0,0,+1)).
        let p0 = [[1.0, 1.0, 2.0], [0.0, 0.0, 0.0]];
        let p1 = [[1.0, 1.0, 3.0], [0.0, 0.0, 0.0]];
        let gt = Pose::identity();
        let pred = pose(Vector3::z(), 0.0, Vector3::new(0.0, 0.0, -1.0));
        // pred cloud: (1,1,2) (0,0,0) | (1,1,4) (0,0,1); gt cloud: (1,1,2) (0,0,0) | (1,1,3) (0,0,0).
        // pred -> gt: 0, 0, (1,1,4)->(1,1,3): 1, (0,0,1)->(0,0,0): 1; mean 2/4.
        // gt -> pred: 0, 0, (1,1,3)->(1,1,2) or (1,1,4): 1, (0,0,0)->(0,0,0): 0; mean 1/4.
        assert!((chamfer(&p0, &p1, &pred, &gt) - 1000.0 * 0.75).abs() < 1e-9);
        // Holes excluded: pred {(1,1,2), (1,1,4)}, gt {(1,1,2), (1,1,3)}: distances 0,1 | 0,1.
        assert!((chamfer_mm(&p0, &p1, &pred, &gt) - 1000.0 * 0.5 * (0.5 + 0.5)).abs() < 1e-9);

        // A view-1 point whose nearest neighbour is a view-0 point of the other cloud.
        let p0 = [[0.5, 1.0, 2.0 + 0.1], [5.0, 5.0, 5.0]];
        let p1 = [[0.5, 1.0, 2.0], [5.0, 5.0, 5.0 + 3.0]];
        let pred = pose(Vector3::z(), 0.0, Vector3::new(0.0, 0.0, -0.5));
        // pred cloud: a=(.5,1,2.1) b=(5,5,5) | (.5,1,2.5) (5,5,8.5); gt: a b | (.5,1,2) (5,5,8).
        // pred -> gt: 0, 0, (.5,1,2.5): min(0.4, 0.5) = 0.4 (view-0 a), (5,5,8.5): 0.5.
        // gt -> pred: 0, 0, (.5,1,2): 0.1 (a), (5,5,8): 0.5.
        let want = 1000.0 * ((0.16 + 0.25) / 4.0 + (0.01 + 0.25) / 4.0);
        let got = chamfer(&p0, &p1, &pred, &Pose::identity());
        assert!((got - want).abs() < 1e-3, "{got} vs {want}");
        let want_mm = 1000.0 * 0.5 * ((0.4 + 0.5) / 4.0 + (0.1 + 0.5) / 4.0);
        let got_mm = chamfer_mm(&p0, &p1, &pred, &Pose::identity());
        assert!((got_mm - want_mm).abs() < 1e-3, "{got_mm} vs {want_mm}");
    }
}
