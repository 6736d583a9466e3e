//! Loading a dense d x s matrix (one scene per column) from a file: NumPy `.npy` (f32 or f64, C or
//! Fortran order) or the raw format `u64 rows, u64 cols, then rows*cols f64`, all little-endian,
//! row-major.

use std::fs;
use std::io::Cursor;
use std::path::Path;

use anyhow::{bail, ensure, Context, Result};

/// On-disk layout of a matrix file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum MatrixFormat {
    /// NumPy .npy, 2-D, dtype float32 or float64, C or Fortran order.
    Npy,
    /// 16-byte header (u64 rows, u64 cols, little-endian) followed by row-major f64 values.
    Raw,
}

impl MatrixFormat {
    /// `.npy` (any case) means NumPy; every other name means raw.
    pub fn from_path(path: &Path) -> MatrixFormat {
        match path.extension().and_then(|e| e.to_str()) {
            Some(ext) if ext.eq_ignore_ascii_case("npy") => MatrixFormat::Npy,
            _ => MatrixFormat::Raw,
        }
    }
}

/// Column-major values, kept in the precision of the file.
#[derive(Clone, Debug, PartialEq)]
pub enum MatrixValues {
    F32(Vec<f32>),
    F64(Vec<f64>),
}

/// A dense matrix of `rows` (d) x `cols` (s), stored column by column.
#[derive(Clone, Debug, PartialEq)]
pub struct Matrix {
    pub rows: usize,
    pub cols: usize,
    pub values: MatrixValues,
}

/// Splits column-major `values` of a `rows` x `cols` matrix into its columns.
pub fn columns_of<T>(values: &[T], rows: usize, cols: usize) -> Vec<&[T]> {
    if rows == 0 {
        vec![&values[..0]; cols]
    } else {
        values.chunks_exact(rows).take(cols).collect()
    }
}

/// Reads a matrix file; `format` None chooses by extension (see [`MatrixFormat::from_path`]).
pub fn load_matrix(path: &Path, format: Option<MatrixFormat>) -> Result<Matrix> {
    let format = format.unwrap_or_else(|| MatrixFormat::from_path(path));
    let bytes =
        fs::read(path).with_context(|| format!("cannot read matrix file {}", path.display()))?;
    let parsed = match format {
        MatrixFormat::Npy => parse_npy(&bytes),
        MatrixFormat::Raw => parse_raw(&bytes),
    };
    parsed.with_context(|| format!("invalid {format:?} matrix file {}", path.display()))
}

/// Parses the raw format from memory.
pub fn parse_raw(bytes: &[u8]) -> Result<Matrix> {
    ensure!(
        bytes.len() >= 16,
        "file has {} bytes, shorter than the 16-byte header (u64 rows, u64 cols)",
        bytes.len()
    );
    let (header, body) = bytes.split_at(16);
    let mut word = [0u8; 8];
    word.copy_from_slice(&header[..8]);
    let rows = u64::from_le_bytes(word);
    word.copy_from_slice(&header[8..]);
    let cols = u64::from_le_bytes(word);
    let expected = rows
        .checked_mul(cols)
        .and_then(|n| n.checked_mul(8))
        .with_context(|| format!("header size {rows} x {cols} overflows"))?;
    ensure!(
        body.len() as u64 == expected,
        "header says {rows} x {cols} f64 values ({expected} bytes) but {} bytes follow",
        body.len()
    );
    let rows = usize::try_from(rows).context("row count does not fit in memory")?;
    let cols = usize::try_from(cols).context("column count does not fit in memory")?;
    let mut values = vec![0.0f64; rows * cols];
    for (k, chunk) in body.chunks_exact(8).enumerate() {
        word.copy_from_slice(chunk);
        let (i, j) = (k / cols, k % cols);
        values[j * rows + i] = f64::from_le_bytes(word);
    }
    Ok(Matrix {
        rows,
        cols,
        values: MatrixValues::F64(values),
    })
}

/// Parses a 2-D float32/float64 .npy file from memory.
pub fn parse_npy(bytes: &[u8]) -> Result<Matrix> {
    let file = npyz::NpyFile::new(Cursor::new(bytes)).context("bad .npy header")?;
    let shape = file.shape().to_vec();
    ensure!(
        shape.len() == 2,
        "expected a 2-D array (d x s), got shape {shape:?}"
    );
    let rows = usize::try_from(shape[0]).context("row count does not fit in memory")?;
    let cols = usize::try_from(shape[1]).context("column count does not fit in memory")?;
    let order = file.order();
    let dtype = file.dtype();
    let size = match &dtype {
        npyz::DType::Plain(ts) if ts.type_char() == npyz::TypeChar::Float => ts.size_field(),
        other => bail!(
            "unsupported dtype {}: expected float32 or float64",
            other.descr()
        ),
    };
    let values = match size {
        4 => MatrixValues::F32(to_column_major(
            file.into_vec::<f32>().context("reading float32 data")?,
            rows,
            cols,
            order,
        )?),
        8 => MatrixValues::F64(to_column_major(
            file.into_vec::<f64>().context("reading float64 data")?,
            rows,
            cols,
            order,
        )?),
        other => bail!("unsupported float size of {other} bytes: expected float32 or float64"),
    };
    Ok(Matrix { rows, cols, values })
}

fn to_column_major<T: Copy + Default>(
    stored: Vec<T>,
    rows: usize,
    cols: usize,
    order: npyz::Order,
) -> Result<Vec<T>> {
    ensure!(
        stored.len() == rows * cols,
        "shape {rows} x {cols} needs {} values, file holds {}",
        rows * cols,
        stored.len()
    );
    Ok(match order {
        npyz::Order::Fortran => stored,
        npyz::Order::C => {
            let mut out = vec![T::default(); rows * cols];
            for i in 0..rows {
                for j in 0..cols {
                    out[j * rows + i] = stored[i * cols + j];
                }
            }
            out
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raw_bytes(rows: u64, cols: u64, values: &[f64]) -> Vec<u8> {
        let mut out = rows.to_le_bytes().to_vec();
        out.extend_from_slice(&cols.to_le_bytes());
        for v in values {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out
    }

    #[test]
    fn raw_is_row_major_and_sizes_are_checked() {
        let m = parse_raw(&raw_bytes(2, 3, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0])).unwrap();
        assert_eq!((m.rows, m.cols), (2, 3));
        assert_eq!(
            m.values,
            MatrixValues::F64(vec![1.0, 4.0, 2.0, 5.0, 3.0, 6.0])
        );
        assert!(parse_raw(&raw_bytes(2, 3, &[1.0; 5])).is_err());
        assert!(parse_raw(&[0u8; 7]).is_err());
        assert!(parse_raw(&raw_bytes(u64::MAX, 3, &[])).is_err());
    }

    #[test]
    fn npy_c_and_fortran_orders_give_the_same_matrix() {
        use npyz::WriterBuilder;
        let c_values = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0]; // 2 x 3, row-major
        let mut c_bytes = Vec::new();
        {
            let mut writer = npyz::WriteOptions::new()
                .default_dtype()
                .shape(&[2, 3])
                .writer(&mut c_bytes)
                .begin_nd()
                .unwrap();
            writer.extend(c_values.iter().copied()).unwrap();
            writer.finish().unwrap();
        }
        let f_values = [1.0f64, 4.0, 2.0, 5.0, 3.0, 6.0]; // same matrix, column-major
        let mut f_bytes = Vec::new();
        {
            let mut writer = npyz::WriteOptions::new()
                .default_dtype()
                .order(npyz::Order::Fortran)
                .shape(&[2, 3])
                .writer(&mut f_bytes)
                .begin_nd()
                .unwrap();
            writer.extend(f_values.iter().copied()).unwrap();
            writer.finish().unwrap();
        }
        let c = parse_npy(&c_bytes).unwrap();
        let f = parse_npy(&f_bytes).unwrap();
        assert_eq!(
            c.values,
            MatrixValues::F32(vec![1.0, 4.0, 2.0, 5.0, 3.0, 6.0])
        );
        assert_eq!(f.values, MatrixValues::F64(f_values.to_vec()));
        assert!(parse_npy(b"not an npy file at all").is_err());
    }
}
