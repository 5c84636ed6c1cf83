//! Surface normals of a camera-frame point cloud, shared by point-to-plane ICP and FPFH.

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use super::cloud::{to_f64, NnIndex};

/// Unit normals by PCA over each point's `k` nearest neighbours (itself included): the
/// eigenvector of the smallest covariance eigenvalue, flipped to face the camera at the
/// origin so that both views orient shared surfaces alike. `index` is built on `points`.
pub fn estimate_normals(points: &[[f32; 3]], index: &NnIndex<3>, k: usize) -> Vec<[f32; 3]> {
    points
        .par_iter()
        .map(|p| {
            let nbrs: Vec<Vector3<f64>> = index.knn(p, k).into_iter().map(|i| to_f64(&points[i])).collect();
            let mean = nbrs.iter().sum::<Vector3<f64>>() / nbrs.len() as f64;
            let cov = nbrs.iter().fold(Matrix3::zeros(), |acc, q| acc + (q - mean) * (q - mean).transpose());
            let eig = cov.symmetric_eigen();
            let mut n = eig.eigenvectors.column(eig.eigenvalues.imin()).into_owned();
            if n.dot(&to_f64(p)) > 0.0 {
                n = -n;
            }
            [n.x as f32, n.y as f32, n.z as f32]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plane_normals_face_the_camera() {
        let mut rng = crate::rng::Rng::new(3);
        // The plane z = 2 - 0.5 x, seen from the origin: normal ∝ (0.5, 0, 1) flipped to -z.
        let pts: Vec<[f32; 3]> = (0..2000)
            .map(|_| {
                let (x, y) = (rng.range(-1.0, 1.0), rng.range(-1.0, 1.0));
                [x as f32, y as f32, (2.0 - 0.5 * x) as f32]
            })
            .collect();
        let index = NnIndex::new(&pts).unwrap();
        let want = -Vector3::new(0.5, 0.0, 1.0).normalize();
        for n in estimate_normals(&pts, &index, 20) {
            assert!(to_f64(&n).dot(&want) > 0.9999, "{n:?}");
        }
    }
}
