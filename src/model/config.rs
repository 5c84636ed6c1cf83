//! Which network: the full PointMBF or one of the paper's ablations (Tables 2, 3, 4, 6).
//! Every variant is this one config read by the same model code.

use serde::{Deserialize, Serialize};

/// BatchNorm2d statistics at inference.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum BnMode {
    /// Running statistics (model.eval()): the default, and what validation uses.
    Eval,
    /// Statistics of each view's batch tensor, as the reference test.py runs (it never calls
    /// model.eval()); training always uses these.
    Batch,
}

/// The four fusion points: encoder stages s0, s1, s2 and decoder stage u0.
pub const STAGES: [&str; 4] = ["ds_0", "ds_1", "ds_2", "up_0"];

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetConfig {
    /// The visual (ResNet18 U-Net) branch.
    pub visual: bool,
    /// The geometric (KPFCN) branch.
    pub geometric: bool,
    /// LLT's depth-guided dilated-convolution encoder as the visual branch (Table 2, "Visual
    /// (LLT)"; `llt::Llt`), in a visual-only net.
    pub llt: bool,
    /// Depth as a 4th input channel of the visual branch (Table 2, "Visual (RGB-D)").
    pub rgbd_input: bool,
    /// Bidirectional fusion at each of STAGES.
    pub fuse: [bool; 4],
    /// Geometric-to-visual direction of the fusion (point features into the image).
    pub g2v: bool,
    /// Visual-to-geometric direction (image features into the points).
    pub v2g: bool,
    /// Add the fused features to the branch's own (true) or replace them (Table 2, "wo res").
    pub residual: bool,
    /// The final per-pixel concat + Linear(64 -> 32); without it the visual branch's output
    /// (or the geometric one's, gathered per pixel, in a geometric-only net) is the descriptor.
    pub final_concat: bool,
    /// Cross-attention from the image into the points at each of STAGES (Table 2, "Trans";
    /// `fusion::CrossAttention`), beside or in place of the bidirectional fusion.
    pub attention: [bool; 4],
    /// The final fusion by DenseFusion's head in place of the concat + Linear (Table 2, "DF";
    /// `fusion::DenseFusion`); needs both branches' descriptors.
    pub dense_fusion: bool,
    /// Image neighbours per point read by V2G (the i2p table's first columns): 16 in training,
    /// 32 at test. None reads the table's full width.
    pub k_v2g: Option<usize>,
}

impl Default for NetConfig {
    fn default() -> Self {
        NetConfig {
            visual: true,
            geometric: true,
            llt: false,
            rgbd_input: false,
            fuse: [true; 4],
            g2v: true,
            v2g: true,
            residual: true,
            final_concat: true,
            attention: [false; 4],
            dense_fusion: false,
            k_v2g: None,
        }
    }
}

/// The named variants, as `--variant` spells them.
pub const VARIANTS: [&str; 18] = [
    "full",
    "visual",
    "geometric",
    "rgbd",
    "cat",
    "no-residual",
    "encoder",
    "decoder",
    "no-concat",
    "encoder-no-concat",
    "decoder-no-concat",
    "v2g",
    "g2v",
    "v2g-no-concat",
    "g2v-no-concat",
    "df",
    "trans",
    "llt",
];

/// Which modules the descriptor depends on, by the network's data flow (see
/// [`NetConfig::live`]); the others are not built. Stages 0-4 are s0, s1, s2, u0 and u1;
/// fusion s runs after stage s.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Live {
    pub visual: [bool; 5],
    pub geometric: [bool; 5],
    pub g2v: [bool; 4],
    pub v2g: [bool; 4],
    pub attention: [bool; 4],
}

impl NetConfig {
    /// [`NetConfig::variant`], or an error listing the known names.
    pub fn named(name: &str) -> crate::error::Result<NetConfig> {
        NetConfig::variant(name).ok_or_else(|| {
            crate::error::Error::Invalid(format!("unknown variant `{name}` (known: {})", VARIANTS.join(", ")))
        })
    }

    pub fn variant(name: &str) -> Option<NetConfig> {
        let full = NetConfig::default();
        let no_fusion = NetConfig { fuse: [false; 4], ..full.clone() };
        Some(match name {
            "full" => full,
            // UR&R-like: the visual branch alone.
            "visual" => NetConfig { geometric: false, final_concat: false, ..no_fusion },
            "geometric" => NetConfig { visual: false, final_concat: false, ..no_fusion },
            "rgbd" => NetConfig { geometric: false, rgbd_input: true, final_concat: false, ..no_fusion },
            "llt" => NetConfig { geometric: false, llt: true, final_concat: false, ..no_fusion },
            "cat" => no_fusion,
            "no-residual" => NetConfig { residual: false, ..full },
            "encoder" => NetConfig { fuse: [true, true, true, false], ..full },
            "decoder" => NetConfig { fuse: [false, false, false, true], ..full },
            "no-concat" => NetConfig { final_concat: false, ..full },
            "encoder-no-concat" => NetConfig { fuse: [true, true, true, false], final_concat: false, ..full },
            "decoder-no-concat" => NetConfig { fuse: [false, false, false, true], final_concat: false, ..full },
            "v2g" => NetConfig { g2v: false, ..full },
            "g2v" => NetConfig { v2g: false, ..full },
            "v2g-no-concat" => NetConfig { g2v: false, final_concat: false, ..full },
            "g2v-no-concat" => NetConfig { v2g: false, final_concat: false, ..full },
            // The other fusion strategies of Table 2, each on the CAT network.
            "df" => NetConfig { dense_fusion: true, ..no_fusion },
            // "High-level features": the encoder's two down-sampled stages.
            "trans" => NetConfig { attention: [false, true, true, false], ..no_fusion },
            _ => return None,
        })
    }

    /// The variant's name, when the config is a named one (the V2G width aside).
    pub fn name(&self) -> Option<&'static str> {
        let me = NetConfig { k_v2g: None, ..self.clone() };
        VARIANTS.into_iter().find(|n| NetConfig::variant(n).as_ref() == Some(&me))
    }

    /// The descriptor reads the geometric branch's output. Without the final concat, one
    /// branch gives it: the one the other fuses into. That is the image whenever G2V runs,
    /// and the points in a V2G-only net (the paper's V2G-only row, 91.4 % at 5 deg, beats the
    /// visual branch alone, 89.9 %, which an image descriptor untouched by fusion would equal).
    pub fn point_descriptor(&self) -> bool {
        let g2v_runs = self.g2v && (0..4).any(|s| self.fuses(s));
        self.geometric && (self.final_concat || !self.visual || !g2v_runs)
    }

    /// Cross-attention runs at stage `s` (both branches present).
    pub fn attends(&self, s: usize) -> bool {
        self.visual && self.geometric && self.attention[s]
    }

    /// The descriptor reads the visual branch's output.
    pub fn image_descriptor(&self) -> bool {
        self.visual && (self.final_concat || !self.point_descriptor())
    }

    /// The modules that can reach the descriptor, found backwards from it: stage s of a
    /// branch is needed when its output is (its fused output feeds stage s+1, the decoder
    /// reads the encoder's fused s0 and s1 outputs as skips), and a fusion direction when
    /// the branch it writes into is needed after it; a fusion reads both branches' inputs.
    pub fn live(&self) -> Live {
        // need_*[s]: the branch's output after fusion s (s = 4: the u1 output).
        let (mut need_i, mut need_p) = ([false; 5], [false; 5]);
        need_i[4] = self.image_descriptor();
        need_p[4] = self.point_descriptor();
        let mut live =
            Live { visual: [false; 5], geometric: [false; 5], g2v: [false; 4], v2g: [false; 4], attention: [false; 4] };
        for s in (0..5).rev() {
            // Stage s's own output, before fusion s.
            let (mut pre_i, mut pre_p) = (need_i[s], need_p[s]);
            if s < 4 {
                live.g2v[s] = self.fuses(s) && self.g2v && need_i[s];
                live.v2g[s] = self.fuses(s) && self.v2g && need_p[s];
                live.attention[s] = self.attends(s) && need_p[s];
                let any = live.g2v[s] || live.v2g[s] || live.attention[s];
                pre_i |= any;
                pre_p |= any;
            }
            live.visual[s] = self.visual && pre_i;
            live.geometric[s] = self.geometric && pre_p;
            // What stage s reads: the previous output, and for u0 (u1) the s1 (s0) skip.
            for (live_s, need) in [(live.visual[s], &mut need_i), (live.geometric[s], &mut need_p)] {
                if live_s && s > 0 {
                    need[s - 1] = true;
                    if s >= 3 {
                        need[4 - s] = true;
                    }
                }
            }
        }
        live
    }

    /// Fusion runs at stage `s` in the directions asked for (both branches present).
    pub fn fuses(&self, s: usize) -> bool {
        self.visual && self.geometric && self.fuse[s] && (self.g2v || self.v2g)
    }
}
