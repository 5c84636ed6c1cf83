//! In-memory image types passed between stages (pure data, no I/O).

/// Depth in metres, row-major, 0 = missing.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthMap {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl DepthMap {
    pub fn new(width: usize, height: usize) -> Self {
        DepthMap { width, height, data: vec![0.0; width * height] }
    }

    /// From raw sensor units (e.g. millimetres) with `scale` units per metre.
    /// Both 0 and 65535 mean "no measurement" in real data (7-Scenes stores 65535).
    pub fn from_u16(width: usize, height: usize, raw: &[u16], scale: f32) -> Self {
        let data = raw.iter().map(|&v| if v == 0 || v == u16::MAX { 0.0 } else { v as f32 / scale }).collect();
        DepthMap { width, height, data }
    }

    #[inline]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }
}
