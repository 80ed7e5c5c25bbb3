//! Dense row-major `f32` matrices and their `.npy` files: the arrays that
//! `recell features` and `recell dataset` hand to training, and the golden files
//! that training hands back to the Rust tests.

use std::io::Write;
use std::path::Path;

use npyz::{AutoSerialize, WriterBuilder};

use crate::error::{FileError, create_file};

/// A row-major matrix: one row per frame, one column per feature.
#[derive(Debug, Clone, PartialEq)]
pub struct Matrix {
    rows: usize,
    cols: usize,
    data: Vec<f32>,
}

impl Matrix {
    /// Wraps `data`, which must hold `rows * cols` values.
    pub fn from_vec(rows: usize, cols: usize, data: Vec<f32>) -> Self {
        assert_eq!(
            data.len(),
            rows * cols,
            "matrix data does not match its shape"
        );
        Self { rows, cols, data }
    }

    pub fn zeros(rows: usize, cols: usize) -> Self {
        Self::from_vec(rows, cols, vec![0.0; rows * cols])
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    pub fn cols(&self) -> usize {
        self.cols
    }

    pub fn row(&self, index: usize) -> &[f32] {
        &self.data[index * self.cols..(index + 1) * self.cols]
    }

    pub fn row_mut(&mut self, index: usize) -> &mut [f32] {
        &mut self.data[index * self.cols..(index + 1) * self.cols]
    }

    pub fn column(&self, index: usize) -> impl Iterator<Item = f32> + '_ {
        self.data.iter().skip(index).step_by(self.cols).copied()
    }

    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }

    /// Keeps the first `rows` rows.
    pub fn truncate_rows(&mut self, rows: usize) {
        self.rows = self.rows.min(rows);
        self.data.truncate(self.rows * self.cols);
    }

    /// Joins two matrices with the same row count side by side.
    pub fn hstack(&self, right: &Matrix) -> Matrix {
        assert_eq!(self.rows, right.rows, "hstack needs equal row counts");
        let cols = self.cols + right.cols;
        let mut data = Vec::with_capacity(self.rows * cols);
        for r in 0..self.rows {
            data.extend_from_slice(self.row(r));
            data.extend_from_slice(right.row(r));
        }
        Matrix::from_vec(self.rows, cols, data)
    }

    /// Writes a float32 `.npy` file of shape (rows, cols).
    pub fn write_npy(&self, path: &Path) -> Result<(), FileError> {
        let io_error = |e| FileError::io(path, e);
        let mut out = create_file(path)?;
        let mut writer = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&[self.rows as u64, self.cols as u64])
            .writer(&mut out)
            .begin_nd()
            .map_err(io_error)?;
        writer.extend(self.data.iter().copied()).map_err(io_error)?;
        writer.finish().map_err(io_error)?;
        out.flush().map_err(io_error)
    }

    /// Reads a two-dimensional `.npy` file of float32 or float64 (C or Fortran order).
    pub fn read_npy(path: &Path) -> Result<Matrix, FileError> {
        let bytes = std::fs::read(path).map_err(|e| FileError::io(path, e))?;
        let npy = npyz::NpyFile::new(&bytes[..]).map_err(|e| FileError::io(path, e))?;
        let shape = npy.shape().to_vec();
        let [rows, cols] = shape[..] else {
            return Err(FileError::invalid(
                path,
                format!("expected a 2-D array, found shape {shape:?}"),
            ));
        };
        let fortran_order = npy.order() == npyz::Order::Fortran;
        let dtype = npy.dtype();
        let data = if dtype == <f32 as AutoSerialize>::default_dtype() {
            npy.into_vec::<f32>()
        } else if dtype == <f64 as AutoSerialize>::default_dtype() {
            npy.into_vec::<f64>()
                .map(|v| v.into_iter().map(|x| x as f32).collect())
        } else {
            let descr = dtype.descr();
            return Err(FileError::invalid(
                path,
                format!("expected float32 or float64 data, found dtype {descr}"),
            ));
        }
        .map_err(|e| FileError::io(path, e))?;
        let (rows, cols) = (rows as usize, cols as usize);
        if fortran_order {
            let row_major = (0..rows * cols)
                .map(|i| data[(i % cols) * rows + i / cols])
                .collect();
            return Ok(Matrix::from_vec(rows, cols, row_major));
        }
        Ok(Matrix::from_vec(rows, cols, data))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_round_trip_keeps_shape_and_values() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.npy");
        let m = Matrix::from_vec(2, 3, vec![1.0, -2.5, 3.25, 0.0, 1e-7, f32::MAX]);
        m.write_npy(&path).unwrap();
        assert_eq!(Matrix::read_npy(&path).unwrap(), m);
    }

    #[test]
    fn fortran_order_files_read_row_major() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.npy");
        let mut file = std::fs::File::create(&path).unwrap();
        let mut writer = npyz::WriteOptions::<f32>::new()
            .default_dtype()
            .order(npyz::Order::Fortran)
            .shape(&[2, 3])
            .writer(&mut file)
            .begin_nd()
            .unwrap();
        // Column by column: the matrix [[1, 2, 3], [4, 5, 6]].
        writer.extend([1.0, 4.0, 2.0, 5.0, 3.0, 6.0]).unwrap();
        writer.finish().unwrap();
        assert_eq!(
            Matrix::read_npy(&path).unwrap().as_slice(),
            &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
        );
    }

    #[test]
    fn hstack_joins_rows() {
        let a = Matrix::from_vec(2, 1, vec![1.0, 2.0]);
        let b = Matrix::from_vec(2, 2, vec![3.0, 4.0, 5.0, 6.0]);
        assert_eq!(a.hstack(&b).as_slice(), &[1.0, 3.0, 4.0, 2.0, 5.0, 6.0]);
    }

    #[test]
    fn unwritable_path_names_the_file() {
        let err = Matrix::zeros(1, 1)
            .write_npy(Path::new("/nonexistent-dir/x.npy"))
            .unwrap_err();
        assert!(err.to_string().contains("/nonexistent-dir/x.npy"), "{err}");
    }
}
