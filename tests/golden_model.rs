//! The network against the reference's recorded forward pass (shared/golden/mini48_*), on the
//! recorded index tables: every intermediate and the final descriptors within 1e-4 of each
//! tensor's scale, in eval mode and with batch-statistics BatchNorm; then the correspondences
//! (identical indices) and the alignment on the recorded subsets.

use mbf_pipe::model::golden::{check_case, TOLERANCE};

#[test]
fn mini48_every_recorded_tensor_matches() {
    let Some(dir) = mbf_pipe::shared::shared_path("golden/mini48_io.safetensors") else { return };
    let diffs = check_case(dir.parent().unwrap(), "mini48").unwrap();
    let mut bad = Vec::new();
    for d in &diffs {
        println!("{:<28} {:?} max abs {:.3e} rel {:.3e}", d.name, d.shape, d.max_abs, d.rel);
        if !(d.rel <= TOLERANCE) {
            bad.push(d.name.clone());
        }
    }
    // Every stage output, every block and fusion sub-step, the final features (both BN modes).
    assert!(diffs.len() >= 60, "only {} recorded tensors were compared", diffs.len());
    let musts =
        ["final.pcs_F_0", "trainbn.final.pcs_F_0", "up0.out.feat_p", "pre.i2p.maxpool", "corr.pairs", "align.Rt"];
    for must in musts.into_iter().chain(["trainbn.corr.pairs", "trainbn.align.Rt", "align.corr_loss"]) {
        assert!(diffs.iter().any(|d| d.name == must), "{must} was not compared");
    }
    assert!(bad.is_empty(), "over tolerance: {bad:?}");
}
