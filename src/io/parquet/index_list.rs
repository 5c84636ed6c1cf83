//! list<int32> columns (the shards' index tables, millions of values per frame) encoded by
//! us: the parquet crate's DELTA_BINARY_PACKED encoder and its level builder cost ~5 ns a
//! value, a quarter of prepare's CPU. The format is the specification's, so every reader
//! decodes it: one v1 data page per row, RLE levels, DELTA_BINARY_PACKED values in blocks
//! of 128 (4 miniblocks of 32, as the parquet crate lays them out), uncompressed.

use bytes::Bytes;
use parquet::basic::{Compression, Encoding, Repetition};
use parquet::column::writer::ColumnCloseResult;
use parquet::errors::{ParquetError, Result};
use parquet::file::metadata::ColumnChunkMetaData;
use parquet::file::page_index::offset_index::{OffsetIndexMetaData, PageLocation};
use parquet::schema::types::ColumnDescPtr;

const BLOCK: usize = 128;
const MINIBLOCKS: usize = 4;
const MINI: usize = BLOCK / MINIBLOCKS;

fn uleb(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push(v as u8 | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn zigzag(out: &mut Vec<u8>, v: i64) {
    uleb(out, ((v << 1) ^ (v >> 63)) as u64);
}

/// `v` at `W` bits each, least significant bit first, into `W` words: a bit cursor moves
/// from value to value, written out 32 times by the macro so that with `W` a constant
/// every shift, branch and store index is fixed. (Left to LLVM, most widths stayed loops,
/// a serial, mispredicted chain at ~2 ns a value.)
fn pack_width<const W: usize>(v: &[u32; MINI], words: &mut [u32; MINI]) {
    macro_rules! unrolled {
        ($($i:literal)*) => {
            let (mut acc, mut bits, mut word) = (0u64, 0usize, 0usize);
            $(
                acc |= u64::from(v[$i]) << bits;
                bits += W;
                if bits >= 32 {
                    words[word] = acc as u32;
                    word += 1;
                    acc >>= 32;
                    bits -= 32;
                }
            )*
            let _ = (acc, word);
        };
    }
    unrolled!(0 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16 17 18 19 20 21 22 23 24 25 26 27 28 29 30 31);
}

type Packer = fn(&[u32; MINI], &mut [u32; MINI]);
macro_rules! packers {
    ($($w:literal)*) => { [$(pack_width::<$w> as Packer),*] };
}
const PACKERS: [Packer; 33] =
    packers!(0 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16 17 18 19 20 21 22 23 24 25 26 27 28 29 30 31 32);

/// `v` (32 values) at `width` bits each: exactly `width` little-endian 32-bit words.
fn pack(out: &mut Vec<u8>, v: &[u32; MINI], width: u32) {
    let mut words = [0u32; MINI];
    PACKERS[width as usize](v, &mut words);
    let mut bytes = [0u8; 4 * MINI];
    for (b, w) in bytes.chunks_exact_mut(4).zip(&words) {
        b.copy_from_slice(&w.to_le_bytes());
    }
    out.extend_from_slice(&bytes[..4 * width as usize]);
}

crate::cpu::avx2_dispatch! {
/// `values` as DELTA_BINARY_PACKED: header (block size, miniblocks, count, first value),
/// then per block of 128 deltas the zigzag minimum, 4 bit widths and the miniblocks of
/// (delta − minimum), the last one padded with zeros. Deltas wrap in i32, as readers undo.
/// Compiled for AVX2 too: the deltas, minima and widths are 8-lane integer loops there.
pub fn delta_binary_packed(values: &[i32], out: &mut Vec<u8>) {
    uleb(out, BLOCK as u64);
    uleb(out, MINIBLOCKS as u64);
    uleb(out, values.len() as u64);
    zigzag(out, values.first().map_or(0, |&v| i64::from(v)));
    let n_deltas = values.len().saturating_sub(1);
    // At most 4 bytes a delta, plus each block's minimum and widths.
    out.reserve(4 * n_deltas + (n_deltas / BLOCK + 1) * (10 + MINIBLOCKS));
    let mut deltas = [0i32; BLOCK];
    for base in (0..n_deltas).step_by(BLOCK) {
        let n = BLOCK.min(n_deltas - base);
        for (j, d) in deltas[..n].iter_mut().enumerate() {
            *d = values[base + j + 1].wrapping_sub(values[base + j]);
        }
        let min = deltas[..n].iter().copied().fold(i32::MAX, i32::min);
        zigzag(out, i64::from(min));
        let widths_at = out.len();
        // Widths of miniblocks past the last value stay 0 and have no bytes.
        out.extend_from_slice(&[0; MINIBLOCKS]);
        for (m, mini) in deltas[..n].chunks(MINI).enumerate() {
            let mut packed = [0u32; MINI];
            for (p, &d) in packed.iter_mut().zip(mini) {
                *p = d.wrapping_sub(min) as u32;
            }
            let width = 32 - packed.iter().fold(0, |a, &p| a | p).leading_zeros();
            out[widths_at + m] = width as u8;
            pack(out, &packed, width);
        }
    }
}
}

/// A run of `count` equal levels in the RLE / bit-packing hybrid (levels here are at most
/// 3, so a value takes one byte).
fn rle_run(out: &mut Vec<u8>, count: usize, value: u8) {
    uleb(out, (count as u64) << 1);
    out.push(value);
}

/// The thrift (compact protocol) header of a v1 data page of `size` uncompressed bytes:
/// PageHeader { 1: type = DATA_PAGE, 2 and 3: sizes, 5: DataPageHeader { 1: num_values,
/// 2: DELTA_BINARY_PACKED, 3 and 4: RLE levels } }. Written here, apart from the body, so
/// that bodies need not be concatenated behind their headers before the row group copies
/// them into the file.
fn page_header(out: &mut Vec<u8>, size: usize, num_values: usize) {
    const I32: u8 = 5;
    const STRUCT: u8 = 12;
    // A field header is (id delta << 4) | type; an i32 is a zigzag varint.
    let field_i32 = |out: &mut Vec<u8>, v: i32| {
        out.push(1 << 4 | I32);
        zigzag(out, i64::from(v));
    };
    field_i32(out, 0);
    field_i32(out, size as i32);
    field_i32(out, size as i32);
    out.push(2 << 4 | STRUCT);
    field_i32(out, num_values as i32);
    field_i32(out, Encoding::DELTA_BINARY_PACKED as i32);
    field_i32(out, Encoding::RLE as i32);
    field_i32(out, Encoding::RLE as i32);
    out.extend_from_slice(&[0, 0]);
}

/// A column chunk as its pieces (page headers and bodies) in file order, read as one
/// stream when the row group writer splices it into the file.
pub struct Pieces {
    pieces: Vec<Bytes>,
    len: u64,
}

impl Pieces {
    /// The bytes from `start` on, as pieces.
    fn tail(&self, start: u64) -> std::collections::VecDeque<Bytes> {
        let mut skip = start as usize;
        let mut out = std::collections::VecDeque::new();
        for p in &self.pieces {
            if skip >= p.len() {
                skip -= p.len();
            } else {
                out.push_back(p.slice(skip..));
                skip = 0;
            }
        }
        out
    }
}

/// The reader [`Pieces`] hands out.
pub struct PiecesReader(std::collections::VecDeque<Bytes>);

impl std::io::Read for PiecesReader {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        while let Some(p) = self.0.front_mut() {
            if p.is_empty() {
                self.0.pop_front();
                continue;
            }
            let n = p.len().min(buf.len());
            buf[..n].copy_from_slice(&p[..n]);
            bytes::Buf::advance(p, n);
            return Ok(n);
        }
        Ok(0)
    }
}

impl parquet::file::reader::Length for Pieces {
    fn len(&self) -> u64 {
        self.len
    }
}

impl parquet::file::reader::ChunkReader for Pieces {
    type T = PiecesReader;
    fn get_read(&self, start: u64) -> Result<PiecesReader> {
        Ok(PiecesReader(self.tail(start)))
    }
    fn get_bytes(&self, start: u64, length: usize) -> Result<Bytes> {
        let mut out = vec![0; length];
        std::io::Read::read_exact(&mut self.get_read(start)?, &mut out)?;
        Ok(out.into())
    }
}

/// One list<int32> column of a row group, one data page per row.
pub struct IndexColumn {
    descr: ColumnDescPtr,
    chunk: Pieces,
    pages: Vec<PageLocation>,
    levels: i64,
    rows: i64,
    /// The definition level of an item (an empty list's is 0).
    item_def: u8,
}

impl IndexColumn {
    /// `descr` must be the leaf of a non-nullable list of int32 (one repetition level).
    pub fn new(descr: ColumnDescPtr) -> Result<Self> {
        let def = descr.max_def_level();
        let item_optional = descr.self_type().get_basic_info().repetition() == Repetition::OPTIONAL;
        if descr.physical_type() != parquet::basic::Type::INT32
            || descr.max_rep_level() != 1
            || def != 1 + i16::from(item_optional)
        {
            return Err(ParquetError::General(format!("{}: not a non-null list of int32", descr.path())));
        }
        Ok(IndexColumn {
            descr,
            chunk: Pieces { pieces: Vec::new(), len: 0 },
            pages: Vec::new(),
            levels: 0,
            rows: 0,
            item_def: def as u8,
        })
    }

    /// Appends the rows of `list` (no null lists, no null items).
    pub fn write(&mut self, list: &arrow::array::ListArray) -> Result<()> {
        use arrow::array::{Array, AsArray};
        let items = list.values().as_primitive_opt::<arrow::datatypes::Int32Type>();
        let items =
            items.ok_or_else(|| ParquetError::General(format!("{}: items are not int32", self.descr.path())))?;
        if list.null_count() > 0 {
            return Err(ParquetError::General(format!("{}: null lists are not written", self.descr.path())));
        }
        let offsets = list.value_offsets();
        let (first, last) = (offsets[0] as usize, offsets[offsets.len() - 1] as usize);
        // The rows' own items only: a sliced list keeps the whole child array.
        if items.slice(first, last - first).null_count() > 0 {
            return Err(ParquetError::General(format!("{}: null items are not written", self.descr.path())));
        }
        let values = items.values();
        for row in offsets.windows(2) {
            self.write_row(&values[row[0] as usize..row[1] as usize])?;
        }
        Ok(())
    }

    fn write_row(&mut self, v: &[i32]) -> Result<()> {
        let levels = v.len().max(1);
        let mut body = Vec::new();
        // v1 page: repetition then definition levels, each with a 4-byte length.
        let section = |body: &mut Vec<u8>, runs: &[(usize, u8)]| {
            let at = body.len();
            body.extend_from_slice(&[0; 4]);
            for &(count, value) in runs.iter().filter(|r| r.0 > 0) {
                rle_run(body, count, value);
            }
            let len = (body.len() - at - 4) as u32;
            body[at..at + 4].copy_from_slice(&len.to_le_bytes());
        };
        section(&mut body, &[(1, 0), (levels - 1, 1)]);
        let def = if v.is_empty() { 0 } else { self.item_def };
        section(&mut body, &[(levels, def)]);
        delta_binary_packed(v, &mut body);
        let mut header = Vec::with_capacity(32);
        page_header(&mut header, body.len(), levels);
        let size = header.len() + body.len();
        // Page sizes are i32 in the format (the header's too, being smaller).
        let Ok(page_size) = i32::try_from(size) else {
            return Err(ParquetError::General(format!(
                "{}: a row of {} values is over 2 GiB",
                self.descr.path(),
                v.len()
            )));
        };
        self.pages.push(PageLocation {
            offset: self.chunk.len as i64,
            compressed_page_size: page_size,
            first_row_index: self.rows,
        });
        self.chunk.pieces.extend([Bytes::from(header), Bytes::from(body)]);
        self.chunk.len += size as u64;
        self.levels += levels as i64;
        self.rows += 1;
        Ok(())
    }

    /// The chunk and what the row group writer needs to splice it in.
    pub fn close(self) -> Result<(Pieces, ColumnCloseResult)> {
        let size = self.chunk.len as i64;
        let metadata = ColumnChunkMetaData::builder(self.descr)
            .set_compression(Compression::UNCOMPRESSED)
            .set_encodings(vec![Encoding::RLE, Encoding::DELTA_BINARY_PACKED])
            .set_total_compressed_size(size)
            .set_total_uncompressed_size(size)
            .set_num_values(self.levels)
            .set_data_page_offset(0)
            .build()?;
        let close = ColumnCloseResult {
            bytes_written: size as u64,
            rows_written: self.rows as u64,
            metadata,
            bloom_filter: None,
            column_index: None,
            offset_index: Some(OffsetIndexMetaData {
                page_locations: self.pages,
                unencoded_byte_array_data_bytes: None,
            }),
        };
        Ok((self.chunk, close))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delta_binary_packed_bytes_by_hand() {
        let enc = |v: &[i32]| {
            let mut out = Vec::new();
            delta_binary_packed(v, &mut out);
            out
        };
        // Header: block 128 (uleb 0x80 0x01), 4 miniblocks, count, zigzag first value.
        assert_eq!(enc(&[]), [0x80, 0x01, 4, 0, 0]);
        assert_eq!(enc(&[-3]), [0x80, 0x01, 4, 1, 5]);
        // Deltas 1,1,1,1: minimum 1 (zigzag 2), all widths 0, no miniblock bytes.
        assert_eq!(enc(&[1, 2, 3, 4, 5]), [0x80, 0x01, 4, 5, 2, 2, 0, 0, 0, 0]);
        // Deltas -2,-2,-2,1,1,1,1: minimum -2 (zigzag 3); values 0,0,0,3,3,3,3 then 25 zeros
        // at 2 bits: word 0 = bits 6..14 set = 0x3FC0, word 1 = 0.
        assert_eq!(enc(&[7, 5, 3, 1, 2, 3, 4, 5]), [0x80, 0x01, 4, 8, 14, 3, 2, 0, 0, 0, 0xC0, 0x3F, 0, 0, 0, 0, 0, 0]);
    }

    #[test]
    fn every_width_packs_as_a_bit_by_bit_writer() {
        let mut rng = crate::rng::Rng::new(7);
        for width in 0..=32u32 {
            let mask = if width == 32 { u32::MAX } else { (1u32 << width) - 1 };
            let mut v = [0u32; MINI];
            v.iter_mut().for_each(|x| *x = rng.next_u64() as u32 & mask);
            let mut want = vec![0u8; 4 * width as usize];
            for (i, &x) in v.iter().enumerate() {
                for b in 0..width as usize {
                    let bit = i * width as usize + b;
                    want[bit / 8] |= (((x >> b) & 1) as u8) << (bit % 8);
                }
            }
            let mut got = Vec::new();
            pack(&mut got, &v, width);
            assert_eq!(got, want, "width {width}");
        }
    }

    #[test]
    fn page_header_is_thrift_compact_by_hand() {
        // A whole file of such pages is read back in the parent module's tests; here the
        // header alone against thrift's compact encoding by hand: field 1 (type, i32 0),
        // fields 2 and 3 (300: zigzag 600 = 0xD8 0x04), field 5 as a struct (delta 2), its
        // fields 1-4 (num_values 7: zigzag 14; encodings 5, 3, 3: zigzag 10, 6, 6), two stops.
        let mut h = Vec::new();
        page_header(&mut h, 300, 7);
        assert_eq!(h, [0x15, 0, 0x15, 0xD8, 0x04, 0x15, 0xD8, 0x04, 0x2C, 0x15, 14, 0x15, 10, 0x15, 6, 0x15, 6, 0, 0]);
    }
}
