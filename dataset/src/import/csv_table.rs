//! A CSV file with a header row, read record by record (the `csv` crate),
//! whose errors name the file, the line and the column; or split into
//! parts at line ends to be read in parallel ([`CsvTable::parts`]).

use super::ImportError;
use csv::{ByteRecord, Reader};
use std::collections::HashMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// Bytes of the reader's buffer.
const BUFFER: usize = 1 << 20;
/// Parts smaller than this are not worth a thread of their own.
const MIN_PART_BYTES: u64 = 4 << 20;

pub(super) struct CsvTable {
    path: PathBuf,
    reader: Reader<QuoteWatch<std::io::Take<File>>>,
    /// Column index by lower-case header name.
    columns: HashMap<String, usize>,
    headers: Vec<String>,
    /// Where this table's bytes begin in the file (a part's records
    /// report their places relative to it).
    start: u64,
}

impl CsvTable {
    pub(super) fn open(path: &Path) -> Result<Self, ImportError> {
        let file = File::open(path).map_err(|e| ImportError::io(path, e))?;
        let mut reader = builder(true).from_reader(QuoteWatch::new(file.take(u64::MAX)));
        let headers: Vec<String> = match reader.headers() {
            Ok(headers) => headers.iter().map(|h| h.trim().to_string()).collect(),
            Err(e) => return Err(csv_error(path, 0, e)),
        };
        if headers.iter().all(String::is_empty) {
            return Err(ImportError::io(path, "empty: no header row"));
        }
        let columns = headers.iter().enumerate().map(|(i, h)| (h.to_ascii_lowercase(), i)).collect();
        Ok(Self { path: path.to_path_buf(), reader, columns, headers, start: 0 })
    }

    /// The records of `path` as up to `count` tables over consecutive byte
    /// ranges, each beginning at a line's start and knowing the header: read
    /// one per thread, they give the file's records in order. A small file
    /// is one part. A part cut inside a quoted field (which may hold a line
    /// end) reads wrongly: after reading, check [`Self::saw_quotes`] and read
    /// the file whole where any part did.
    pub(super) fn parts(path: &Path, count: usize) -> Result<Vec<Self>, ImportError> {
        let whole = Self::open(path)?;
        let first_record = whole.reader.position().byte();
        let end = std::fs::metadata(path).map_err(|e| ImportError::io(path, e))?.len();
        let count = (((end - first_record) / MIN_PART_BYTES) as usize).clamp(1, count.max(1));
        if count == 1 {
            return Ok(vec![whole]);
        }
        let mut starts = vec![first_record];
        for k in 1..count {
            let guess = first_record + (end - first_record) * k as u64 / count as u64;
            let start = next_line_start(path, guess.max(*starts.last().expect("one start")))?;
            if start < end {
                starts.push(start);
            }
        }
        starts.push(end);
        let part = |(start, stop): (u64, u64)| -> Result<Self, ImportError> {
            let mut file = File::open(path).map_err(|e| ImportError::io(path, e))?;
            file.seek(SeekFrom::Start(start)).map_err(|e| ImportError::io(path, e))?;
            Ok(Self {
                path: whole.path.clone(),
                reader: builder(false).from_reader(QuoteWatch::new(file.take(stop - start))),
                columns: whole.columns.clone(),
                headers: whole.headers.clone(),
                start,
            })
        };
        starts.windows(2).map(|w| part((w[0], w[1]))).collect()
    }

    /// Whether the bytes read so far held a quote character.
    pub(super) fn saw_quotes(&self) -> bool {
        self.reader.get_ref().saw_quote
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
        let more = self.reader.read_byte_record(record).map_err(|e| csv_error(&self.path, self.start, e))?;
        if more && record.len() != self.headers.len() {
            let message =
                format!("{} columns where the header has {} (wrong column count)", record.len(), self.headers.len());
            return Err(self.bad(record, message));
        }
        Ok(more)
    }

    /// Field `column` of `record` as a finite number.
    pub(super) fn number(&self, record: &ByteRecord, column: usize) -> Result<f64, ImportError> {
        let text = self.text(record, column)?;
        match text.parse::<f64>() {
            Ok(value) if value.is_finite() => Ok(value),
            _ => Err(self.bad(record, format!("column `{}`: {text:?} is not a finite number", self.headers[column]))),
        }
    }

    /// Field `column` of `record` as text, without the spaces around it.
    pub(super) fn text<'r>(&self, record: &'r ByteRecord, column: usize) -> Result<&'r str, ImportError> {
        let field = record.get(column).unwrap_or_default().trim_ascii();
        std::str::from_utf8(field)
            .map_err(|_| self.bad(record, format!("column `{}`: not UTF-8 text", self.headers[column])))
    }

    /// Where `record` begins in the file: the byte offset an error names
    /// the line of ([`Self::error_at`]).
    pub(super) fn offset(&self, record: &ByteRecord) -> u64 {
        self.start + record.position().map_or(0, csv::Position::byte)
    }

    /// An error at `record`'s line.
    pub(super) fn bad(&self, record: &ByteRecord, message: String) -> ImportError {
        self.error_at(self.offset(record), message)
    }

    /// An error at the line holding byte `offset` of the file.
    pub(super) fn error_at(&self, offset: u64, message: String) -> ImportError {
        ImportError::at(&self.path, offset, message)
    }
}

/// A reader of fields trimmed by [`CsvTable::text`] (trimming every field of
/// every record costs more), of any column count (checked against the
/// header by [`CsvTable::next`]).
fn builder(has_headers: bool) -> csv::ReaderBuilder {
    let mut builder = csv::ReaderBuilder::new();
    builder.has_headers(has_headers).flexible(true).buffer_capacity(BUFFER);
    builder
}

/// The offset of the first line start at or after `offset` (the byte after
/// the next line end; the file's end if none).
fn next_line_start(path: &Path, offset: u64) -> Result<u64, ImportError> {
    let mut file = File::open(path).map_err(|e| ImportError::io(path, e))?;
    file.seek(SeekFrom::Start(offset.saturating_sub(1))).map_err(|e| ImportError::io(path, e))?;
    let mut at = offset.saturating_sub(1);
    let mut buffer = [0u8; 4096];
    loop {
        let read = file.read(&mut buffer).map_err(|e| ImportError::io(path, e))?;
        if read == 0 {
            return Ok(at);
        }
        if let Some(end) = memchr::memchr(b'\n', &buffer[..read]) {
            return Ok(at + end as u64 + 1);
        }
        at += read as u64;
    }
}

/// A reader that notes whether a quote character passed through it.
struct QuoteWatch<R> {
    inner: R,
    saw_quote: bool,
}

impl<R> QuoteWatch<R> {
    fn new(inner: R) -> Self {
        Self { inner, saw_quote: false }
    }
}

impl<R: Read> Read for QuoteWatch<R> {
    fn read(&mut self, buffer: &mut [u8]) -> std::io::Result<usize> {
        let read = self.inner.read(buffer)?;
        self.saw_quote |= memchr::memchr(b'"', &buffer[..read]).is_some();
        Ok(read)
    }
}

fn csv_error(path: &Path, start: u64, error: csv::Error) -> ImportError {
    match error.position() {
        Some(position) => ImportError::at(path, start + position.byte(), error.to_string()),
        None => ImportError::io(path, error),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every record of `tables`, in order, as text.
    fn records(tables: Vec<CsvTable>) -> Vec<String> {
        let mut all = Vec::new();
        for mut table in tables {
            let mut record = ByteRecord::new();
            while table.next(&mut record).unwrap() {
                all.push((0..record.len()).map(|c| table.text(&record, c).unwrap()).collect::<Vec<_>>().join(","));
            }
        }
        all
    }

    #[test]
    fn the_parts_of_a_file_hold_its_records_in_order_each_once() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.csv");
        // 12 MB: parts of at least MIN_PART_BYTES.
        let mut text = String::from("id,frame,x\n");
        for i in 0..600_000 {
            text.push_str(&format!("{},{},{:.3}\n", i % 97, i, i as f64 * 0.25));
        }
        std::fs::write(&path, &text).unwrap();
        let parts = CsvTable::parts(&path, 3).unwrap();
        assert!(parts.len() >= 2, "{} parts", parts.len());
        assert!(parts.iter().all(|p| p.column(&["X"]).unwrap() == 2), "every part knows the header");
        let whole = records(vec![CsvTable::open(&path).unwrap()]);
        assert_eq!(whole.len(), 600_000);
        assert_eq!(records(parts), whole);
    }

    #[test]
    fn an_error_in_a_later_part_names_the_files_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.csv");
        let mut text = String::from("a,b\n");
        // 12 MB: two parts.
        for i in 0..3_000_000 {
            text.push_str(if i == 2_900_000 { "1,2,3\n" } else { "1,2\n" });
        }
        std::fs::write(&path, &text).unwrap();
        let mut parts = CsvTable::parts(&path, 2).unwrap();
        assert_eq!(parts.len(), 2);
        let mut record = ByteRecord::new();
        let error = loop {
            match parts[1].next(&mut record) {
                Ok(true) => {}
                Ok(false) => panic!("the bad line was not found"),
                Err(e) => break e.to_string(),
            }
        };
        assert!(error.contains("line 2900002") && error.contains("wrong column count"), "{error}");
    }

    #[test]
    fn quotes_are_noticed() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.csv");
        std::fs::write(&path, "a,b\n\"x\ny\",2\n").unwrap();
        let mut table = CsvTable::open(&path).unwrap();
        assert_eq!(records(vec![CsvTable::open(&path).unwrap()]), ["x\ny,2"]);
        let mut record = ByteRecord::new();
        while table.next(&mut record).unwrap() {}
        assert!(table.saw_quotes());
    }
}
