//! What a LAZ file's own bytes say about its sizes, checked before the `laz` crate trusts them.
//!
//! The LAZ decompressor sizes buffers and walks tables by what the file states: the chunk
//! table's count of chunks, the `laszip encoded` VLR's point items, every chunk's layer sizes
//! (LAZ 1.4, point formats 6 to 10) and, for chunks of variable size, the table's points per
//! chunk. A corrupt or hostile file can state a chunk of 4 GB in a file of 2 kB, list no items,
//! or count more points than its chunks hold; the crate then allocates what it is told (ending
//! the process), `expect`s an item, or indexes past its table (a panic). Each is checked here
//! from the raw bytes, before [`las::Reader`] is made, and refused with the file and the byte.
//!
//! The layouts (LASzip, `laszip encoded` VLR record 22204; chunk table and layered chunks as
//! the LASzip 3.4 reader and the `laz` crate 0.13 read them):
//! - the point data start with a `u64`: the chunk table's offset; a writer that could not seek
//!   back leaves it unset and puts the offset in the file's last 8 bytes instead;
//! - the table: `u32` version, `u32` number of chunks, then its entries, arithmetic coded;
//! - the VLR: `u16` compressor (1 point-wise, 2 point-wise chunked, 3 layered chunked), `u16`
//!   coder, 4 bytes of version, `u32` options, `u32` points per chunk (0 or `u32::MAX`: each
//!   chunk's count is in the table), two `i64` of special EVLRs, `u16` number of items, then per
//!   item its `u16` type, size and version;
//! - a layered chunk: its first point raw (every item's bytes), a `u32` point count, one `u32`
//!   size per layer (Point14: 9, RGB14: 1, RGBNIR14: 2, WavePacket14: 1, Byte14: one per byte),
//!   then the layers, back to back; the next chunk starts after the last layer.

use super::{FormatError, Place, invalid, io_error, read_full};
use crate::blobs::input::Input;
use std::cell::Cell;
use std::io::{BufReader, Read, Seek, SeekFrom};

/// How far the stack may grow below the point where points are asked for while the LAZ
/// decompressor reads. A valid stream needs a few kilobytes: the decoder's calls are a dozen
/// frames deep.
pub(super) const DECODER_STACK_BYTES: usize = 256 << 10;

thread_local! {
    /// The stack's address where [`arm_stack_bound`] was called on this thread; 0 when unarmed.
    static STACK_BASE: Cell<usize> = const { Cell::new(0) };
}

/// An address on the current stack frame (the stack grows down on the targets built).
fn stack_here() -> usize {
    let marker = 0u8;
    std::hint::black_box(&marker) as *const u8 as usize
}

/// The bytes under the LAZ decompressor, refusing to be read once the stack has grown more than
/// [`DECODER_STACK_BYTES`] below where [`arm_stack_bound`] was called on this thread.
///
/// The laz crate's GPS time decoder (LASzip's `GPSTIME11` v2, as in LASzip itself) calls itself
/// once for every "switch to another sequence" symbol it decodes, and a corrupt or hostile
/// stream can code such symbols back to back without end: hundreds of calls per byte of input,
/// until the stack overflows, which aborts the whole process (a Rust stack overflow cannot be
/// caught). The decoder reads a byte every few hundred of those calls at the least, and this
/// reader then answers with an error, which unwinds the calls as any read error does.
pub(super) struct StackBound<R>(pub R);

/// Armed while points are read; restores the previous arming when dropped.
pub(super) struct Armed(usize);

/// Counts the stack's growth from here on this thread for every [`StackBound`], until the
/// guard is dropped.
pub(super) fn arm_stack_bound() -> Armed {
    Armed(STACK_BASE.replace(stack_here()))
}

impl Drop for Armed {
    fn drop(&mut self) {
        STACK_BASE.set(self.0);
    }
}

impl<R: Read> Read for StackBound<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let base = STACK_BASE.get();
        if base != 0 && base.saturating_sub(stack_here()) > DECODER_STACK_BYTES {
            return Err(std::io::Error::other(format!(
                "the LAZ decoder recursed past {} KiB of stack: its GPS times switch sequence \
                 without end (a corrupt chunk)",
                DECODER_STACK_BYTES >> 10
            )));
        }
        self.0.read(buf)
    }
}

impl<R: Seek> Seek for StackBound<R> {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        self.0.seek(to)
    }
}

/// The `laszip encoded` VLR's fields that the checks use.
#[derive(Clone, Debug, PartialEq, Eq)]
struct LaszipVlr {
    compressor: u16,
    chunk_points: u32,
    /// `(type, size, version)` per item.
    items: Vec<(u16, u16, u16)>,
}

impl LaszipVlr {
    fn variable_chunks(&self) -> bool {
        self.chunk_points == 0 || self.chunk_points == u32::MAX
    }

    /// Whether the decompressor is the layered one (it goes by the first item's version).
    fn layered(&self) -> bool {
        self.items
            .first()
            .is_some_and(|&(_, _, v)| v == 3 || v == 4)
    }

    /// Layer sizes each chunk states, over all items.
    fn layers(&self) -> u64 {
        self.items
            .iter()
            .map(|&(kind, size, _)| match kind {
                10 => 9,               // Point14
                12 => 2,               // RGBNIR14: RGB and NIR
                14 => u64::from(size), // Byte14: a layer per byte
                _ => 1,                // RGB14, WavePacket14
            })
            .sum()
    }

    fn record_bytes(&self) -> u64 {
        self.items.iter().map(|&(_, size, _)| u64::from(size)).sum()
    }
}

/// The fields of a LAS header the checks need.
pub(super) struct LazFile {
    /// Where the VLRs start.
    pub vlrs_at: u64,
    pub vlrs: u32,
    pub points_start_bytes: u64,
    pub record_bytes: u64,
    pub points: u64,
    pub size_bytes: u64,
}

/// Runs every check on a LAZ file; `f`'s position is left anywhere.
pub(super) fn check(file: &str, f: &mut Input, laz: &LazFile) -> Result<(), FormatError> {
    let table_at = check_chunk_count(file, f, laz)?;
    let Some((vlr_at, data)) = laszip_vlr_data(file, f, laz)? else {
        // the LAZ reader names a missing VLR
        return Ok(());
    };
    let Some(vlr) = check_items(file, vlr_at, &data, laz.record_bytes)? else {
        return Ok(());
    };
    check_chunks(file, f, laz, &vlr, table_at)
}

/// The `u64` at byte `at` of the file, `None` when the file ends before its 8 bytes.
pub(super) fn u64_at(file: &str, f: &mut Input, at: u64) -> Result<Option<u64>, FormatError> {
    f.seek(SeekFrom::Start(at)).map_err(io_error(file))?;
    let mut b = [0u8; 8];
    let n = read_full(f, &mut b).map_err(io_error(file))?;
    Ok((n == b.len()).then(|| u64::from_le_bytes(b)))
}

/// The chunk table's place, found as the LAZ reader finds it (at the offset the point data
/// start with, or at the one in the file's last 8 bytes when that one is not past the start),
/// and its count of chunks (the `u32` after its version) against the bytes of compressed points
/// before it: every chunk holds at least its first point raw. The LAZ reader reserves memory for
/// every chunk the table counts.
fn check_chunk_count(file: &str, f: &mut Input, laz: &LazFile) -> Result<Option<u64>, FormatError> {
    let start = laz.points_start_bytes;
    let past_start = |offset: u64| (offset as i64) > start as i64;
    let mut table_at = u64_at(file, f, start)?;
    if !table_at.is_some_and(past_start) && laz.size_bytes >= 8 {
        table_at = u64_at(file, f, laz.size_bytes - 8)?;
    }
    let Some(table_at) = table_at.filter(|&at| past_start(at)) else {
        return Ok(None);
    };
    let Some(count_at) = table_at.checked_add(4) else {
        return Ok(None);
    };
    f.seek(SeekFrom::Start(count_at)).map_err(io_error(file))?;
    let mut b = [0u8; 4];
    if read_full(f, &mut b).map_err(io_error(file))? < b.len() {
        return Ok(Some(table_at));
    }
    let chunks = u64::from(u32::from_le_bytes(b));
    let data_bytes = table_at.saturating_sub(start.saturating_add(8));
    if chunks.saturating_mul(laz.record_bytes.max(1)) > data_bytes {
        return Err(invalid(
            file,
            Place::byte_field(count_at, "LAZ chunk table, number of chunks"),
            format!(
                "{chunks} chunks, but the compressed points before the chunk table at byte \
                 {table_at} hold {data_bytes} bytes (each chunk starts with a point of {} bytes)",
                laz.record_bytes
            ),
        ));
    }
    Ok(Some(table_at))
}

/// The record data of the first `laszip encoded` VLR (record 22204) and the byte it starts at,
/// read from the VLRs after the header as the `las` crate reads them; `None` when there is none
/// or the file ends inside the VLRs (the `las` crate names that).
fn laszip_vlr_data(
    file: &str,
    f: &mut Input,
    laz: &LazFile,
) -> Result<Option<(u64, Vec<u8>)>, FormatError> {
    f.seek(SeekFrom::Start(laz.vlrs_at))
        .map_err(io_error(file))?;
    let mut r = BufReader::new(&mut *f);
    let mut at = laz.vlrs_at;
    for _ in 0..laz.vlrs {
        let mut head = [0u8; 54];
        if read_full(&mut r, &mut head).map_err(io_error(file))? < head.len() {
            return Ok(None);
        }
        let user = &head[2..18];
        let user = &user[..user.iter().position(|&b| b == 0).unwrap_or(user.len())];
        let record = u16::from_le_bytes([head[18], head[19]]);
        let len = u16::from_le_bytes([head[20], head[21]]);
        if user == b"laszip encoded" && record == 22204 {
            let mut data = vec![0u8; usize::from(len)];
            if read_full(&mut r, &mut data).map_err(io_error(file))? < data.len() {
                return Ok(None);
            }
            return Ok(Some((at + 54, data)));
        }
        r.seek_relative(i64::from(len)).map_err(io_error(file))?;
        at += 54 + u64::from(len);
        if at > laz.size_bytes {
            return Ok(None);
        }
    }
    Ok(None)
}

/// The VLR's point items against the point record: at least one, each item of a fixed layout
/// its own size, the sizes adding up to the record length, and layered items (version 3 or 4)
/// under the layered compressor. The LAZ decompressor splits every record by the items' sizes
/// and panics where they disagree, or where there is no item. `None` when the VLR is too short
/// to hold its fields (the LAZ reader names that).
fn check_items(
    file: &str,
    vlr_at: u64,
    data: &[u8],
    record_bytes: u64,
) -> Result<Option<LaszipVlr>, FormatError> {
    let place = |what: &str| Place::field(&format!("laszip encoded VLR, {what}"));
    let u16_at = |at: usize| {
        data.get(at..at + 2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]))
    };
    let (Some(compressor), Some(chunk_points), Some(count)) = (
        u16_at(0),
        data.get(12..16)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        u16_at(32),
    ) else {
        return Ok(None);
    };
    if count == 0 {
        return Err(invalid(
            file,
            Place::byte_field(vlr_at + 32, "laszip encoded VLR, number of items"),
            "0 items: a LAZ point record is made of at least one item".to_string(),
        ));
    }
    let mut items = Vec::with_capacity(usize::from(count));
    for k in 0..usize::from(count) {
        let (Some(kind), Some(size), Some(version)) =
            (u16_at(34 + 6 * k), u16_at(36 + 6 * k), u16_at(38 + 6 * k))
        else {
            // the LAZ reader names a VLR cut short
            return Ok(None);
        };
        let fixed: Option<u16> = match kind {
            6 => Some(20),      // Point10
            7 | 12 => Some(8),  // GpsTime, RGBNIR14
            8 | 11 => Some(6),  // RGB12, RGB14
            9 | 13 => Some(29), // WavePacket13, WavePacket14
            10 => Some(30),     // Point14
            _ => None,          // bytes (0, 14) of any size, or a type the reader refuses
        };
        if let Some(fixed) = fixed
            && size != fixed
        {
            return Err(invalid(
                file,
                place(&format!("item {k}")),
                format!("an item of type {kind} is {fixed} bytes, not {size}"),
            ));
        }
        items.push((kind, size, version));
    }
    let vlr = LaszipVlr {
        compressor,
        chunk_points,
        items,
    };
    if vlr.record_bytes() != record_bytes {
        return Err(invalid(
            file,
            place("items"),
            format!(
                "the items add up to {} bytes, but the point records are {record_bytes} bytes",
                vlr.record_bytes()
            ),
        ));
    }
    if vlr.layered() && compressor != 3 {
        return Err(invalid(
            file,
            Place::byte_field(vlr_at, "laszip encoded VLR, compressor"),
            format!(
                "compressor {compressor}, but items of version 3 or 4 are layered (compressor 3)"
            ),
        ));
    }
    Ok(Some(vlr))
}

/// The chunks as the decompressor will meet them. For chunks of variable size the table must
/// count the header's points (the decompressor looks each chunk up in it); for layered chunks
/// every chunk's layers must end before the chunk table (the decompressor allocates each layer's
/// stated size before reading it).
fn check_chunks(
    file: &str,
    f: &mut Input,
    laz: &LazFile,
    vlr: &LaszipVlr,
    table_at: Option<u64>,
) -> Result<(), FormatError> {
    let chunked = vlr.compressor == 2 || vlr.compressor == 3;
    let layered = vlr.layered();
    if !(chunked && (layered || vlr.variable_chunks())) || laz.points == 0 {
        return Ok(());
    }
    let no_table = || {
        invalid(
            file,
            Place::byte_field(laz.points_start_bytes, "LAZ chunk table offset"),
            "no chunk table: neither this offset nor the one in the file's last 8 bytes is past \
             the start of the point data, and this LAZ file's chunks cannot be read without it"
                .to_string(),
        )
    };
    let table_at = table_at.ok_or_else(no_table)?;
    // the decompressor reads the table first; where it cannot, it goes on from wherever the
    // failed read left it, so a table that does not read is refused
    f.seek(SeekFrom::Start(table_at)).map_err(io_error(file))?;
    let variable = vlr.variable_chunks();
    let table =
        laz::laszip::ChunkTable::read(&mut BufReader::new(&mut *f), variable).map_err(|e| {
            invalid(
                file,
                Place::byte_field(table_at, "LAZ chunk table"),
                format!("the chunk table cannot be read: {e}"),
            )
        })?;
    // the points each chunk holds, from the table for chunks of variable size
    let counts: Option<Vec<u64>> =
        variable.then(|| table.as_ref().iter().map(|c| c.point_count).collect());
    if let Some(counts) = &counts {
        // a chunk the table says is empty is read to the end
        let mut held = 0u64;
        for &c in counts {
            held = if c == 0 {
                u64::MAX
            } else {
                held.saturating_add(c)
            };
        }
        if held < laz.points {
            return Err(invalid(
                file,
                Place::byte_field(table_at + 4, "LAZ chunk table, number of chunks"),
                format!(
                    "{} chunks of {held} points in all, but the header counts {} points",
                    counts.len(),
                    laz.points
                ),
            ));
        }
    }
    if !layered {
        return Ok(());
    }
    let first_bytes = laz.record_bytes + 4;
    let layers = vlr.layers();
    let head_len = first_bytes + 4 * layers;
    // at most 5 x 65 535 + 4 bytes: the items, which make the record, have a layer per byte at most
    let mut head = vec![0u8; head_len as usize];
    let mut at = laz.points_start_bytes + 8;
    f.seek(SeekFrom::Start(at)).map_err(io_error(file))?;
    let mut r = BufReader::new(&mut *f);
    let mut left = laz.points;
    let mut chunk = 0usize;
    while left > 0 {
        let in_chunk = match &counts {
            Some(counts) => match counts.get(chunk) {
                Some(0) | None => left,
                Some(&c) => c,
            },
            None => u64::from(vlr.chunk_points),
        };
        if read_full(&mut r, &mut head).map_err(io_error(file))? < head.len() {
            // the decompressor names a file that ends inside a chunk
            return Ok(());
        }
        let stated: u64 = head[first_bytes as usize..]
            .chunks_exact(4)
            .map(|b| u64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])))
            .sum();
        let room = table_at.saturating_sub(at + head_len);
        if at + head_len > table_at || stated > room {
            return Err(invalid(
                file,
                Place::byte_field(at + first_bytes, &format!("LAZ chunk {chunk}, layer sizes")),
                format!(
                    "the {layers} layers of the chunk at byte {at} add up to {stated} bytes, but \
                     {room} bytes are left before the chunk table at byte {table_at}"
                ),
            ));
        }
        r.seek_relative(stated as i64).map_err(io_error(file))?;
        at += head_len + stated;
        left = left.saturating_sub(in_chunk.max(1));
        chunk += 1;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_read_deeper_than_the_bound_below_the_arming_is_refused() {
        fn down(depth: usize, r: &mut StackBound<&[u8]>) -> std::io::Result<usize> {
            let pad = std::hint::black_box([0u8; 512]);
            if depth == 0 {
                let mut b = [0u8; 1];
                return r.read(&mut b);
            }
            down(depth - 1, r).map(|n| n + usize::from(pad[0]))
        }
        let bytes = [7u8; 4];
        let mut r = StackBound(&bytes[..]);
        // unarmed: never refused
        assert_eq!(down(1024, &mut r).ok(), Some(1));
        let armed = arm_stack_bound();
        assert_eq!(down(8, &mut r).ok(), Some(1));
        let e = down(1024, &mut r).err().map(|e| e.to_string());
        assert!(
            e.as_deref()
                .is_some_and(|e| e.contains("recursed past 256 KiB")),
            "{e:?}"
        );
        drop(armed);
        assert_eq!(down(1024, &mut r).ok(), Some(1));
    }

    fn vlr(compressor: u16, chunk_points: u32, items: &[(u16, u16, u16)]) -> Vec<u8> {
        let mut d = Vec::new();
        d.extend_from_slice(&compressor.to_le_bytes());
        d.extend_from_slice(&0u16.to_le_bytes());
        d.extend_from_slice(&[3, 4, 0, 0]);
        d.extend_from_slice(&0u32.to_le_bytes());
        d.extend_from_slice(&chunk_points.to_le_bytes());
        d.extend_from_slice(&(-1i64).to_le_bytes());
        d.extend_from_slice(&(-1i64).to_le_bytes());
        d.extend_from_slice(&(items.len() as u16).to_le_bytes());
        for &(t, s, v) in items {
            for x in [t, s, v] {
                d.extend_from_slice(&x.to_le_bytes());
            }
        }
        d
    }

    #[test]
    fn items_are_read_with_their_layers_and_bad_ones_are_refused_naming_the_field() {
        // format 7 with 3 extra bytes: Point14, RGB14, Byte14(3)
        let items = [(10, 30, 3), (11, 6, 3), (14, 3, 3)];
        let v = check_items("f.laz", 100, &vlr(3, 50_000, &items), 39)
            .unwrap_or_else(|e| panic!("{e}"))
            .unwrap_or_else(|| panic!("no VLR"));
        assert_eq!(
            (v.layers(), v.record_bytes(), v.layered()),
            (9 + 1 + 3, 39, true)
        );
        assert!(!v.variable_chunks());
        let rgbnir = check_items("f.laz", 0, &vlr(3, 0, &[(10, 30, 3), (12, 8, 3)]), 38)
            .unwrap_or_else(|e| panic!("{e}"))
            .unwrap_or_else(|| panic!("no VLR"));
        assert_eq!(rgbnir.layers(), 11);
        assert!(rgbnir.variable_chunks());
        let refused = |data: Vec<u8>, record| match check_items("f.laz", 100, &data, record) {
            Err(e) => e.to_string(),
            Ok(v) => panic!("accepted: {v:?}"),
        };
        assert_eq!(
            refused(vlr(3, 50_000, &[]), 30),
            "f.laz: byte 132, laszip encoded VLR, number of items: 0 items: a LAZ point record \
             is made of at least one item"
        );
        assert_eq!(
            refused(vlr(2, 50_000, &items), 39),
            "f.laz: byte 100, laszip encoded VLR, compressor: compressor 2, but items of \
             version 3 or 4 are layered (compressor 3)"
        );
        assert_eq!(
            refused(vlr(3, 50_000, &items), 40),
            "f.laz: laszip encoded VLR, items: the items add up to 39 bytes, but the point \
             records are 40 bytes"
        );
        // a VLR cut short is left for the LAZ reader to name
        let mut cut = vlr(3, 50_000, &items);
        cut.truncate(40);
        assert_eq!(check_items("f.laz", 0, &cut, 39).ok(), Some(None));
    }
}
