//! An XML stream read as blocks that each end just after a given end tag
//! (`</timestep>`) outside any comment, CDATA section or processing
//! instruction, so that every block parses on its own and blocks can be
//! parsed in parallel and joined in order. A caller holds only the few
//! blocks it parses at a time: a file of any size streams.

use super::ImportError;
use memchr::memmem;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

/// Bytes read at a time: a block is about this long (it ends at the last
/// clean cut of what was read), the last one shorter.
const BLOCK_BYTES: usize = 4 << 20;

/// A block of the file and where it begins in it.
pub(super) struct Block {
    pub offset: u64,
    pub bytes: Vec<u8>,
}

pub(super) struct Blocks {
    file: File,
    path: PathBuf,
    end_tag: &'static [u8],
    /// Bytes read but not yet handed out, from `offset` in the file.
    pending: Vec<u8>,
    /// Buffers of blocks given back ([`Self::recycle`]): a new block's
    /// memory is then already mapped, and faulting fresh pages in costs as
    /// much as reading them.
    spare: Vec<Vec<u8>>,
    offset: u64,
    at_end: bool,
}

impl Blocks {
    pub(super) fn open(path: &Path, end_tag: &'static [u8]) -> Result<Self, ImportError> {
        let file = File::open(path).map_err(|e| ImportError::io(path, e))?;
        Ok(Self {
            file,
            path: path.to_path_buf(),
            end_tag,
            pending: Vec::new(),
            spare: Vec::new(),
            offset: 0,
            at_end: false,
        })
    }

    /// The next block; `None` after the last.
    pub(super) fn next_block(&mut self) -> Result<Option<Block>, ImportError> {
        loop {
            let cut = if self.at_end {
                Some(self.pending.len())
            } else if self.pending.len() >= BLOCK_BYTES {
                clean_cut(&self.pending, self.end_tag)
            } else {
                None
            };
            match cut {
                Some(0) => return Ok(None),
                Some(cut) => {
                    let mut rest = self.spare.pop().unwrap_or_default();
                    rest.extend_from_slice(&self.pending[cut..]);
                    self.pending.truncate(cut);
                    let block = Block { offset: self.offset, bytes: std::mem::replace(&mut self.pending, rest) };
                    self.offset += cut as u64;
                    return Ok(Some(block));
                }
                // No clean cut yet (a block of one huge element or comment): read on.
                None => self.read_more()?,
            }
        }
    }

    /// Gives a parsed block's buffer back for a later block.
    pub(super) fn recycle(&mut self, mut block: Block) {
        block.bytes.clear();
        self.spare.push(block.bytes);
    }

    /// Appends up to [`BLOCK_BYTES`] of the file to `pending`.
    fn read_more(&mut self) -> Result<(), ImportError> {
        self.pending.reserve(BLOCK_BYTES);
        let limit = BLOCK_BYTES as u64;
        let read = (&mut self.file).take(limit).read_to_end(&mut self.pending);
        let read = read.map_err(|e| ImportError::io(&self.path, e))?;
        self.at_end = (read as u64) < limit;
        Ok(())
    }
}

/// Just after the last `end_tag` of `bytes` (which begin outside any
/// markup), if that is outside every comment, CDATA section, processing
/// instruction and document type declaration: a place where the stream can
/// be cut.
fn clean_cut(bytes: &[u8], end_tag: &[u8]) -> Option<usize> {
    let at = memmem::rfind(bytes, end_tag)?;
    let before = &bytes[..at];
    // Each construct from its opener (found by its `!` or `?`, bytes rare in
    // data, so the scan is fast) to its closer; openers inside one are
    // passed over with it.
    let mut from = 0;
    while let Some(mark) = memchr::memchr2(b'!', b'?', &before[from..]).map(|m| from + m) {
        from = mark + 1;
        if mark == 0 || before[mark - 1] != b'<' {
            continue;
        }
        let construct = &before[mark - 1..];
        let (opener, closer): (&[u8], &[u8]) = if construct.starts_with(b"<!--") {
            (b"<!--", b"-->")
        } else if construct.starts_with(b"<![CDATA[") {
            (b"<![CDATA[", b"]]>")
        } else if construct.starts_with(b"<?") {
            (b"<?", b"?>")
        } else if construct.starts_with(b"<!DOCTYPE") {
            // With an internal subset (`[ ... ]>`) or without (`>`).
            match memchr::memchr2(b'[', b'>', construct) {
                Some(k) if construct[k] == b'[' => (b"<!DOCTYPE", b"]>"),
                _ => (b"<!DOCTYPE", b">"),
            }
        } else {
            continue;
        };
        let end = memmem::find(&construct[opener.len()..], closer)?;
        from = mark - 1 + opener.len() + end + closer.len();
    }
    Some(at + end_tag.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stream_is_cut_only_after_an_end_tag_outside_comments_cdata_and_instructions() {
        let tag = b"</t>";
        assert_eq!(clean_cut(b"<t>a</t> <t>b</t>  ", tag), Some(17));
        assert_eq!(clean_cut(b"<t>a</t> <!-- <t>b</t> -->", tag), None);
        assert_eq!(clean_cut(b"<!-- c --><t>a</t>", tag), Some(18));
        assert_eq!(clean_cut(b"<![CDATA[ </t>", tag), None);
        assert_eq!(clean_cut(b"<?pi </t>", tag), None);
        assert_eq!(clean_cut(b"<?xml version=\"1.0\"?><t></t>", tag), Some(28));
        assert_eq!(clean_cut(b"no tag here", tag), None);
        // Openers inside another construct are passed over with it.
        assert_eq!(clean_cut(b"<!-- <? <![CDATA[ --><t></t>", tag), Some(28));
        assert_eq!(clean_cut(b"<![CDATA[ <!-- ]]><t></t>", tag), Some(25));
        assert_eq!(clean_cut(b"<!DOCTYPE t [ <!ENTITY e \"</t>\"> ]><t></t>", tag), Some(42));
        assert_eq!(clean_cut(b"<!DOCTYPE t [ <!ENTITY e \"</t>\">", tag), None);
    }

    #[test]
    fn the_blocks_of_a_file_hold_its_bytes_in_order_each_once() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.xml");
        let mut text = String::from("<?xml version=\"1.0\"?>\n<!-- a header </t> -->\n<root>\n");
        for i in 0..600_000 {
            text.push_str(&format!("<t n=\"{i}\"><v/></t>\n"));
            if i == 200_000 {
                // A comment holding the end tag where a block would end.
                text.push_str(&format!("<!-- {} -->\n", "</t>".repeat(BLOCK_BYTES / 4)));
            }
        }
        text.push_str("</root>\n");
        std::fs::write(&path, &text).unwrap();
        let mut blocks = Blocks::open(&path, b"</t>").unwrap();
        let mut joined = Vec::new();
        let mut count = 0;
        while let Some(block) = blocks.next_block().unwrap() {
            assert_eq!(block.offset, joined.len() as u64);
            joined.extend_from_slice(&block.bytes);
            count += 1;
            if joined.len() < text.len() {
                assert!(block.bytes.ends_with(b"</t>"), "block {count} ends inside an element");
                assert!(block.bytes.len() > BLOCK_BYTES / 2, "block {count}: {} bytes", block.bytes.len());
            }
            blocks.recycle(block);
        }
        assert!(count >= 3, "{count} blocks");
        assert_eq!(joined, text.as_bytes());
        let empty = dir.path().join("empty.xml");
        std::fs::write(&empty, "").unwrap();
        assert!(Blocks::open(&empty, b"</t>").unwrap().next_block().unwrap().is_none());
    }
}
