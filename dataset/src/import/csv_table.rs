//! A CSV file with a header row, read record by record (the `csv` crate),
//! whose errors name the file, the line and the column.

use super::ImportError;
use csv::{ByteRecord, ErrorKind, Reader};
use std::collections::HashMap;
use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

pub(super) struct CsvTable {
    path: PathBuf,
    reader: Reader<BufReader<File>>,
    /// Column index by lower-case header name.
    columns: HashMap<String, usize>,
    headers: Vec<String>,
}

impl CsvTable {
    pub(super) fn open(path: &Path) -> Result<Self, ImportError> {
        let file = File::open(path).map_err(|e| ImportError::io(path, e))?;
        let mut reader =
            csv::ReaderBuilder::new().trim(csv::Trim::All).from_reader(BufReader::with_capacity(1 << 20, file));
        let headers: Vec<String> = match reader.headers() {
            Ok(headers) => headers.iter().map(str::to_string).collect(),
            Err(e) => return Err(csv_error(path, e)),
        };
        if headers.iter().all(String::is_empty) {
            return Err(ImportError::io(path, "empty: no header row"));
        }
        let columns = headers.iter().enumerate().map(|(i, h)| (h.to_ascii_lowercase(), i)).collect();
        Ok(Self { path: path.to_path_buf(), reader, columns, headers })
    }

    /// The column of the first of `names` (any case) the header has.
    pub(super) fn column(&self, names: &[&str]) -> Result<usize, ImportError> {
        self.optional_column(names).ok_or_else(|| ImportError::At {
            file: self.path.display().to_string(),
            line: 1,
            message: format!("no column `{}` in the header ({})", names[0], self.headers.join(", ")),
        })
    }

    pub(super) fn optional_column(&self, names: &[&str]) -> Option<usize> {
        names.iter().find_map(|name| self.columns.get(&name.to_ascii_lowercase()).copied())
    }

    /// The next record into `record`; false at the end.
    pub(super) fn next(&mut self, record: &mut ByteRecord) -> Result<bool, ImportError> {
        self.reader.read_byte_record(record).map_err(|e| csv_error(&self.path, e))
    }

    /// Field `column` of `record` as a finite number.
    pub(super) fn number(&self, record: &ByteRecord, column: usize) -> Result<f64, ImportError> {
        let text = self.text(record, column)?;
        match text.parse::<f64>() {
            Ok(value) if value.is_finite() => Ok(value),
            _ => Err(self.bad(record, format!("column `{}`: {text:?} is not a finite number", self.headers[column]))),
        }
    }

    /// Field `column` of `record` as text.
    pub(super) fn text<'r>(&self, record: &'r ByteRecord, column: usize) -> Result<&'r str, ImportError> {
        let field = record.get(column).unwrap_or_default();
        std::str::from_utf8(field)
            .map_err(|_| self.bad(record, format!("column `{}`: not UTF-8 text", self.headers[column])))
    }

    /// An error at `record`'s line.
    pub(super) fn bad(&self, record: &ByteRecord, message: String) -> ImportError {
        ImportError::At {
            file: self.path.display().to_string(),
            line: record.position().map_or(0, csv::Position::line),
            message,
        }
    }
}

fn csv_error(path: &Path, error: csv::Error) -> ImportError {
    let file = path.display().to_string();
    let line = error.position().map(csv::Position::line);
    match (error.kind(), line) {
        (ErrorKind::UnequalLengths { expected_len, len, .. }, Some(line)) => ImportError::At {
            file,
            line,
            message: format!("{len} columns where the header has {expected_len} (wrong column count)"),
        },
        (_, Some(line)) => ImportError::At { file, line, message: error.to_string() },
        (_, None) => ImportError::File { file, message: error.to_string() },
    }
}
