//! A CSV file with a header row, read record by record, whose errors name
//! the file, the line and the column: any CSV by the `csv` crate
//! ([`CsvTable::open`]), or split into parts at line ends to be read in
//! parallel ([`CsvTable::parts`]) by splitting lines at commas, which is
//! several times faster and right for a file without quotes or lone `\r`
//! line ends (a part that meets one stops: read such a file with `open`).

use super::ImportError;
use csv::{ByteRecord, Reader};
use std::collections::HashMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom, Take};
use std::path::{Path, PathBuf};

/// Bytes of a reader's buffer.
const BUFFER: usize = 1 << 20;
/// Parts smaller than this are not worth a thread of their own.
const MIN_PART_BYTES: u64 = 4 << 20;

pub(super) struct CsvTable {
    path: PathBuf,
    source: Source,
    /// Column index by lower-case header name.
    columns: HashMap<String, usize>,
    headers: Vec<String>,
    /// Where this table's bytes begin in the file (a part's records
    /// report their places relative to it).
    start: u64,
}

enum Source {
    /// The `csv` crate's reader, into its record (copied to ours).
    Csv(Box<Reader<File>>, ByteRecord),
    /// A part of a file, split at line ends and commas.
    Plain(PlainLines),
}

/// One record's fields, unquoted, untrimmed.
#[derive(Default)]
pub(super) struct Record {
    /// The fields, one byte apart.
    bytes: Vec<u8>,
    /// Where each field ends in `bytes`.
    ends: Vec<usize>,
    /// Where the record begins in its table's bytes.
    position: u64,
}

impl Record {
    pub(super) fn new() -> Self {
        Self::default()
    }

    fn len(&self) -> usize {
        self.ends.len()
    }

    fn get(&self, field: usize) -> Option<&[u8]> {
        let end = *self.ends.get(field)?;
        let start = if field == 0 { 0 } else { self.ends[field - 1] + 1 };
        Some(&self.bytes[start..end])
    }

    /// `line`'s fields (split at every comma), as the record at `position`.
    fn split(&mut self, line: &[u8], position: u64) {
        self.bytes.clear();
        self.bytes.extend_from_slice(line);
        self.ends.clear();
        // Eight bytes at a time: the commas of a word as the high bits of
        // its bytes that are zero after XOR with commas (exact, no carries
        // between bytes). A third of the time a byte at a time took.
        const LOW7: u64 = 0x7f7f_7f7f_7f7f_7f7f;
        let words = line.chunks_exact(8);
        let tail = words.remainder();
        for (k, word) in words.enumerate() {
            let x = u64::from_le_bytes(word.try_into().expect("8 bytes")) ^ 0x2c2c_2c2c_2c2c_2c2c;
            let mut commas = !(((x & LOW7) + LOW7) | x | LOW7);
            while commas != 0 {
                self.ends.push(8 * k + commas.trailing_zeros() as usize / 8);
                commas &= commas - 1;
            }
        }
        let tail_start = line.len() - tail.len();
        self.ends.extend(tail.iter().enumerate().filter(|(_, b)| **b == b',').map(|(i, _)| tail_start + i));
        self.ends.push(line.len());
        self.position = position;
    }

    fn copy(&mut self, record: &ByteRecord) {
        self.bytes.clear();
        self.ends.clear();
        for (k, field) in record.iter().enumerate() {
            if k > 0 {
                self.bytes.push(b',');
            }
            self.bytes.extend_from_slice(field);
            self.ends.push(self.bytes.len());
        }
        self.position = record.position().map_or(0, csv::Position::byte);
    }
}

impl CsvTable {
    /// Any CSV file, quoted fields and all, read from its first record on.
    pub(super) fn open(path: &Path) -> Result<Self, ImportError> {
        let file = File::open(path).map_err(|e| ImportError::io(path, e))?;
        let mut builder = csv::ReaderBuilder::new();
        // Any column count (checked against the header by `next`).
        builder.has_headers(true).flexible(true).buffer_capacity(BUFFER);
        let mut reader = builder.from_reader(file);
        let headers: Vec<String> = match reader.headers() {
            Ok(headers) => headers.iter().map(|h| h.trim().to_string()).collect(),
            Err(e) => return Err(csv_error(path, 0, e)),
        };
        if headers.iter().all(String::is_empty) {
            return Err(ImportError::io(path, "empty: no header row"));
        }
        let columns = headers.iter().enumerate().map(|(i, h)| (h.to_ascii_lowercase(), i)).collect();
        let source = Source::Csv(Box::new(reader), ByteRecord::new());
        Ok(Self { path: path.to_path_buf(), source, columns, headers, start: 0 })
    }

    /// The records of `path` as up to `count` tables over consecutive byte
    /// ranges, each beginning at a line's start and knowing the header: read
    /// one per thread, they give the file's records in order. A small file
    /// is one part. Lines are split at commas: after reading, check
    /// [`Self::needs_csv_crate`] and read the file with [`Self::open`] where
    /// any part does (a quoted field may hold a comma or a line end; a lone
    /// `\r` ends a line).
    pub(super) fn parts(path: &Path, count: usize) -> Result<Vec<Self>, ImportError> {
        let whole = Self::open(path)?;
        let Source::Csv(reader, _) = &whole.source else { unreachable!("open reads with the csv crate") };
        let first_record = reader.position().byte();
        let end = std::fs::metadata(path).map_err(|e| ImportError::io(path, e))?.len();
        let count = (((end - first_record) / MIN_PART_BYTES) as usize).clamp(1, count.max(1));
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
                source: Source::Plain(PlainLines::new(file.take(stop - start))),
                columns: whole.columns.clone(),
                headers: whole.headers.clone(),
                start,
            })
        };
        starts.windows(2).map(|w| part((w[0], w[1]))).collect()
    }

    /// Whether a part met a quote character or a lone `\r` (and stopped there).
    pub(super) fn needs_csv_crate(&self) -> bool {
        matches!(&self.source, Source::Plain(lines) if lines.needs_csv_crate)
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
    pub(super) fn next(&mut self, record: &mut Record) -> Result<bool, ImportError> {
        let more = match &mut self.source {
            Source::Csv(reader, scratch) => {
                let more = reader.read_byte_record(scratch).map_err(|e| csv_error(&self.path, self.start, e))?;
                record.copy(scratch);
                more
            }
            Source::Plain(lines) => lines.next(record).map_err(|e| ImportError::io(&self.path, e))?,
        };
        if more && record.len() != self.headers.len() {
            let message =
                format!("{} columns where the header has {} (wrong column count)", record.len(), self.headers.len());
            return Err(self.bad(record, message));
        }
        Ok(more)
    }

    /// Field `column` of `record` as a finite number.
    pub(super) fn number(&self, record: &Record, column: usize) -> Result<f64, ImportError> {
        let text = self.text(record, column)?;
        match text.parse::<f64>() {
            Ok(value) if value.is_finite() => Ok(value),
            _ => Err(self.bad(record, format!("column `{}`: {text:?} is not a finite number", self.headers[column]))),
        }
    }

    /// Field `column` of `record` as a whole number (`12` or `12.0`).
    pub(super) fn whole_number(&self, record: &Record, column: usize) -> Result<f64, ImportError> {
        // Most are digits alone, which parse several times faster as an integer.
        match self.text(record, column)?.parse::<i64>() {
            Ok(value) if value.unsigned_abs() < 1 << 53 => Ok(value as f64),
            _ => self.number(record, column),
        }
    }

    /// Field `column` of `record` as bytes, without the spaces around it.
    pub(super) fn field<'r>(&self, record: &'r Record, column: usize) -> &'r [u8] {
        record.get(column).unwrap_or_default().trim_ascii()
    }

    /// Field `column` of `record` as text, without the spaces around it.
    pub(super) fn text<'r>(&self, record: &'r Record, column: usize) -> Result<&'r str, ImportError> {
        std::str::from_utf8(self.field(record, column))
            .map_err(|_| self.bad(record, format!("column `{}`: not UTF-8 text", self.headers[column])))
    }

    /// Where `record` begins in the file: the byte offset an error names
    /// the line of ([`Self::error_at`]).
    pub(super) fn offset(&self, record: &Record) -> u64 {
        self.start + record.position
    }

    /// An error at `record`'s line.
    pub(super) fn bad(&self, record: &Record, message: String) -> ImportError {
        self.error_at(self.offset(record), message)
    }

    /// An error at the line holding byte `offset` of the file.
    pub(super) fn error_at(&self, offset: u64, message: String) -> ImportError {
        ImportError::at(&self.path, offset, message)
    }
}

/// The lines of a part of a file, as records split at commas; blank lines
/// are skipped, a line's `\r` before its `\n` dropped (as the `csv` crate
/// does). Stops at the first quote character it reads, or `\r` not followed
/// by `\n` (a line end to the `csv` crate), leaving those to the `csv` crate.
struct PlainLines {
    part: Take<File>,
    buffer: Vec<u8>,
    /// Where the unread lines begin in `buffer`.
    next: usize,
    /// Bytes of the part before `buffer`.
    before: u64,
    at_end: bool,
    /// It met a quote or a lone `\r`, and stopped there.
    needs_csv_crate: bool,
}

impl PlainLines {
    fn new(part: Take<File>) -> Self {
        Self { part, buffer: Vec::with_capacity(BUFFER), next: 0, before: 0, at_end: false, needs_csv_crate: false }
    }

    fn next(&mut self, record: &mut Record) -> std::io::Result<bool> {
        loop {
            let unread = &self.buffer[self.next..];
            let line = match memchr::memchr(b'\n', unread) {
                Some(end) => &unread[..end],
                None if self.at_end && !unread.is_empty() => unread,
                None if self.at_end => return Ok(false),
                None => {
                    self.refill()?;
                    continue;
                }
            };
            let position = self.before + self.next as u64;
            self.next += (line.len() + 1).min(unread.len());
            let line = line.strip_suffix(b"\r").unwrap_or(line);
            if !line.is_empty() {
                record.split(line, position);
                return Ok(true);
            }
        }
    }

    /// Drops the lines read and reads on; at a quote, ends the part there.
    fn refill(&mut self) -> std::io::Result<()> {
        self.buffer.drain(..self.next);
        self.before += self.next as u64;
        self.next = 0;
        let kept = self.buffer.len();
        let limit = BUFFER as u64;
        let read = (&mut self.part).take(limit).read_to_end(&mut self.buffer)?;
        self.at_end = (read as u64) < limit;
        // A `\r` last in the buffer is looked at with the next read's bytes.
        let lone_cr = |buffer: &[u8]| {
            let checked = kept.saturating_sub(1);
            memchr::memchr_iter(b'\r', &buffer[checked..])
                .any(|k| buffer.get(checked + k + 1).is_some_and(|&next| next != b'\n'))
        };
        if memchr::memchr(b'"', &self.buffer[kept..]).is_some() || lone_cr(&self.buffer) {
            self.needs_csv_crate = true;
            self.at_end = true;
            self.buffer.clear();
        }
        Ok(())
    }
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
            let mut record = Record::new();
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
        let mut record = Record::new();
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
    fn a_line_is_split_at_every_comma() {
        let mut record = Record::new();
        for line in [
            "",
            ",",
            "a",
            "1,22,333,4444,55555,666666,7777777,88888888,",
            ",,,,,,,,,,,,,,,,,",
            "x,,\u{2c}é,\u{ac}\u{12c}",
        ] {
            record.split(line.as_bytes(), 0);
            let fields: Vec<&[u8]> = (0..record.len()).map(|k| record.get(k).unwrap()).collect();
            assert_eq!(fields, line.as_bytes().split(|b| *b == b',').collect::<Vec<_>>(), "{line:?}");
        }
    }

    #[test]
    fn a_part_stops_at_a_quote_that_open_reads_as_csv() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.csv");
        std::fs::write(&path, "a,b\n\"x\ny\",2\n").unwrap();
        let mut parts = CsvTable::parts(&path, 2).unwrap();
        let mut record = Record::new();
        while parts[0].next(&mut record).unwrap() {}
        assert!(parts[0].needs_csv_crate());
        assert_eq!(records(vec![CsvTable::open(&path).unwrap()]), ["x\ny,2"]);
    }

    #[test]
    fn parts_read_blank_lines_line_ends_and_a_last_line_as_the_csv_crate_does() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.csv");
        std::fs::write(&path, "a,b\r\n1, 2\r\n\n\r\n3,\n,4\n5,6").unwrap();
        let plain = records(CsvTable::parts(&path, 2).unwrap());
        assert_eq!(plain, ["1,2", "3,", ",4", "5,6"]);
        assert_eq!(plain, records(vec![CsvTable::open(&path).unwrap()]));
        // A `\r` alone ends a line to the `csv` crate: such a part stops.
        std::fs::write(&path, "a,b\r1,2\r3,4\r").unwrap();
        let mut parts = CsvTable::parts(&path, 2).unwrap();
        let mut record = Record::new();
        while parts[0].next(&mut record).unwrap() {}
        assert!(parts[0].needs_csv_crate());
        assert_eq!(records(vec![CsvTable::open(&path).unwrap()]), ["1,2", "3,4"]);
    }
}
