//! Reading named tensors from safetensors files (golden recordings, converted weights)
//! into plain vectors, converting the stored dtype to the one asked for.

use crate::error::{Error, Result};
use safetensors::{Dtype, SafeTensors};
use std::path::{Path, PathBuf};

pub struct TensorFile {
    path: PathBuf,
    bytes: Vec<u8>,
}

/// A tensor's shape and values.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor<T> {
    pub shape: Vec<usize>,
    pub data: Vec<T>,
}

impl TensorFile {
    pub fn open(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        SafeTensors::deserialize(&bytes).map_err(|e| Error::format(path, format!("not a safetensors file: {e}")))?;
        Ok(TensorFile { path: path.to_owned(), bytes })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn st(&self) -> SafeTensors<'_> {
        SafeTensors::deserialize(&self.bytes).expect("validated in open")
    }

    fn raw(&self, name: &str) -> Result<(Dtype, Vec<usize>, Vec<u8>)> {
        let st = self.st();
        let t = st.tensor(name).map_err(|e| Error::format(&self.path, format!("tensor `{name}`: {e}")))?;
        Ok((t.dtype(), t.shape().to_vec(), t.data().to_vec()))
    }

    /// The names of all tensors, sorted.
    pub fn names(&self) -> Vec<String> {
        let mut v: Vec<String> = self.st().names().into_iter().map(|s| s.to_string()).collect();
        v.sort();
        v
    }

    pub fn contains(&self, name: &str) -> bool {
        self.st().tensor(name).is_ok()
    }

    /// Any numeric tensor as f64 (f32/f64/i64/i32/u8 stored).
    pub fn f64(&self, name: &str) -> Result<Tensor<f64>> {
        let (dtype, shape, b) = self.raw(name)?;
        let data: Vec<f64> = match dtype {
            Dtype::F32 => b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64).collect(),
            Dtype::F64 => b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect(),
            Dtype::I64 => b.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f64).collect(),
            Dtype::I32 => b.chunks_exact(4).map(|c| i32::from_le_bytes(c.try_into().unwrap()) as f64).collect(),
            Dtype::U8 => b.iter().map(|&x| x as f64).collect(),
            d => return Err(Error::format(&self.path, format!("tensor `{name}`: unsupported dtype {d:?}"))),
        };
        Ok(Tensor { shape, data })
    }

    /// A float tensor as f32 (exact for f32 storage).
    pub fn f32(&self, name: &str) -> Result<Tensor<f32>> {
        let t = self.f64(name)?;
        Ok(Tensor { shape: t.shape, data: t.data.into_iter().map(|x| x as f32).collect() })
    }

    /// An integer tensor as i64 (exact for i64/i32/u8 storage).
    pub fn i64(&self, name: &str) -> Result<Tensor<i64>> {
        let (dtype, shape, b) = self.raw(name)?;
        let data: Vec<i64> = match dtype {
            Dtype::I64 => b.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap())).collect(),
            Dtype::I32 => b.chunks_exact(4).map(|c| i32::from_le_bytes(c.try_into().unwrap()) as i64).collect(),
            Dtype::U8 => b.iter().map(|&x| x as i64).collect(),
            d => return Err(Error::format(&self.path, format!("tensor `{name}`: {d:?} is not an integer dtype"))),
        };
        Ok(Tensor { shape, data })
    }

    /// An [N, 3] float tensor (any leading batch dims of 1) as points.
    pub fn points(&self, name: &str) -> Result<Vec<[f32; 3]>> {
        let t = self.f32(name)?;
        if t.shape.last() != Some(&3) {
            return Err(Error::format(&self.path, format!("tensor `{name}` is {:?}, not [.., 3]", t.shape)));
        }
        Ok(t.data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
    }
}
