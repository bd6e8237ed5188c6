//! Delivered LAS/LAZ flight lines as input: one file per line, already georeferenced by the
//! scanner vendor's software, read as raw point records so that every attribute can ride along
//! untouched to a re-georeferenced output.
//!
//! Accepted: LAS 1.0 to 1.4 and LAZ, point data record formats with GPS time (1, 3, 4, 5 and 6
//! to 10; formats 0 and 2 have no time and are refused, since a point cannot be put back on the
//! trajectory without one). Records are read in chunks into a [`las::PointData`] (the file's own
//! record bytes) through the `las` crate, which decompresses LAZ.
//!
//! Fields read from a record (ASPRS LAS 1.4 R15, tables 7 to 17), by byte offset:
//!
//! | field | formats 1, 3, 4, 5 | formats 6 to 10 |
//! |---|---|---|
//! | X, Y, Z (`i32`, scaled and offset by the header) | 0, 4, 8 | 0, 4, 8 |
//! | intensity (`u16`) | 12 | 12 |
//! | return number / number of returns | byte 14, bits 0-2 / 3-5 | byte 14, bits 0-3 / 4-7 |
//! | scan angle | byte 16, `i8` rank in whole degrees | bytes 18-19, `i16` in 0.006 deg |
//! | point source ID (`u16`) | 18 | 20 |
//! | GPS time (`f64`) | 20 | 22 |
//!
//! GPS time is adjusted standard GPS time (GPS seconds since 1980-01-06 minus 1e9) when the
//! header's global encoding bit 0 is set, GPS seconds of the week otherwise ([`LasTimeBase`]).
//!
//! Errors name the file and the point (`point 1234`, 0-based, in file order) or the header field.

use super::las::{BackgroundFile, LasError, LasSummary};
use super::laz_checks::{self, StackBound, u64_at};
use super::{FormatError, Place, invalid, io_error};
use las::{PointData, PointDataBuilder, Reader};
use serde::Serialize;
use std::fs::File;
use std::io::{BufReader, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// The time base of a LAS file's GPS time field (global encoding bit 0).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LasTimeBase {
    /// Adjusted standard GPS time: GPS seconds since 1980-01-06 00:00 minus 1e9 (bit 0 set).
    AdjustedStandard,
    /// GPS seconds of the week (bit 0 clear); the week is not in the file.
    WeekSeconds,
}

impl LasTimeBase {
    pub fn as_str(self) -> &'static str {
        match self {
            LasTimeBase::AdjustedStandard => "adjusted standard GPS time",
            LasTimeBase::WeekSeconds => "GPS seconds of week",
        }
    }
}

/// Where a record's fields are, by point data record format.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RecordLayout {
    /// Bytes per record, extra bytes included.
    pub record_len: usize,
    /// Formats 6 to 10 (the LAS 1.4 layout).
    pub extended: bool,
}

impl RecordLayout {
    /// The layout of point format `format` with `record_len` bytes per record; `None` for a
    /// format without GPS time or unknown.
    pub fn new(format: u8, record_len: usize) -> Option<RecordLayout> {
        let (extended, min_len) = match format {
            1 => (false, 28),
            3 => (false, 34),
            4 => (false, 57),
            5 => (false, 63),
            6 => (true, 30),
            7 => (true, 36),
            8 => (true, 38),
            9 => (true, 59),
            10 => (true, 67),
            _ => return None,
        };
        (record_len >= min_len).then_some(RecordLayout {
            record_len,
            extended,
        })
    }

    #[inline]
    fn gps_time_at(&self) -> usize {
        if self.extended { 22 } else { 20 }
    }

    /// X, Y, Z as stored (integers before scale and offset).
    #[inline]
    pub fn xyz_raw(&self, rec: &[u8]) -> [i32; 3] {
        [
            i32::from_le_bytes([rec[0], rec[1], rec[2], rec[3]]),
            i32::from_le_bytes([rec[4], rec[5], rec[6], rec[7]]),
            i32::from_le_bytes([rec[8], rec[9], rec[10], rec[11]]),
        ]
    }

    #[inline]
    pub fn set_xyz_raw(&self, rec: &mut [u8], xyz: [i32; 3]) {
        rec[0..4].copy_from_slice(&xyz[0].to_le_bytes());
        rec[4..8].copy_from_slice(&xyz[1].to_le_bytes());
        rec[8..12].copy_from_slice(&xyz[2].to_le_bytes());
    }

    #[inline]
    pub fn intensity(&self, rec: &[u8]) -> u16 {
        u16::from_le_bytes([rec[12], rec[13]])
    }

    /// Return number and number of returns.
    #[inline]
    pub fn returns(&self, rec: &[u8]) -> (u8, u8) {
        let b = rec[14];
        if self.extended {
            (b & 0x0f, b >> 4)
        } else {
            (b & 0x07, (b >> 3) & 0x07)
        }
    }

    /// The scan angle as stored, in degrees.
    #[inline]
    pub fn scan_angle_deg(&self, rec: &[u8]) -> f32 {
        if self.extended {
            i16::from_le_bytes([rec[18], rec[19]]) as f32 * 0.006
        } else {
            rec[16] as i8 as f32
        }
    }

    /// Stores a scan angle (deg): 0.006 deg units clamped to +-180 deg in formats 6 to 10, whole
    /// degrees clamped to +-90 in the others (the LAS specification's ranges).
    #[inline]
    pub fn set_scan_angle_deg(&self, rec: &mut [u8], angle_deg: f32) {
        if self.extended {
            let units = angle_deg as f64 / 0.006;
            let v = (units + 0.5f64.copysign(units)).clamp(-30_000.0, 30_000.0) as i16;
            rec[18..20].copy_from_slice(&v.to_le_bytes());
        } else {
            rec[16] = (angle_deg.round().clamp(-90.0, 90.0) as i8) as u8;
        }
    }

    #[inline]
    pub fn point_source_id(&self, rec: &[u8]) -> u16 {
        let at = if self.extended { 20 } else { 18 };
        u16::from_le_bytes([rec[at], rec[at + 1]])
    }

    #[inline]
    pub fn gps_time_s(&self, rec: &[u8]) -> f64 {
        let at = self.gps_time_at();
        let mut b = [0u8; 8];
        b.copy_from_slice(&rec[at..at + 8]);
        f64::from_le_bytes(b)
    }

    #[inline]
    pub fn set_gps_time_s(&self, rec: &mut [u8], time_s: f64) {
        let at = self.gps_time_at();
        rec[at..at + 8].copy_from_slice(&time_s.to_le_bytes());
    }
}

/// What a LAS/LAZ line's header says, for the pipelines and `lidarmill info`.
#[derive(Clone, Debug, Serialize)]
pub struct LasLineHeader {
    /// `"1.4"`.
    pub version: String,
    pub point_format: u8,
    pub record_bytes: usize,
    pub extra_bytes: u16,
    pub compressed: bool,
    pub points: u64,
    pub time_base: LasTimeBase,
    pub file_source_id: u16,
    /// Scale and offset of X, Y, Z (in the file's units).
    pub scale: [f64; 3],
    pub offset: [f64; 3],
    /// `[min, max]` of X, Y, Z as the header states them (file units).
    pub bounds: [[f64; 3]; 2],
    pub system_identifier: String,
    pub generating_software: String,
    pub vlrs: usize,
    pub evlrs: usize,
}

/// What `header` says of a delivered line, and where its records keep their fields; `file`
/// names it in errors.
///
/// Errors: a point format without GPS time (0, 2) or unknown, or records shorter than their
/// format's fields, named at the header's byte 104.
pub fn line_header(
    file: &str,
    header: &las::Header,
) -> Result<(LasLineHeader, RecordLayout), FormatError> {
    let format = header.point_format();
    let format_number = format
        .to_u8()
        .map_err(|e| las_error(file, Place::byte_field(104, "point data record format"), e))?;
    let record_len = format.len() as usize;
    let Some(layout) = RecordLayout::new(format_number, record_len) else {
        return Err(FormatError::Invalid {
            file: file.to_string(),
            place: Place::byte_field(104, "point data record format"),
            message: format!(
                "point data record format {format_number} has no GPS time; a delivered line needs the time of every point (formats 1, 3, 4, 5, 6 to 10)"
            ),
        });
    };
    let v = header.version();
    let t = header.transforms();
    let b = header.bounds();
    let summary = LasLineHeader {
        version: format!("{}.{}", v.major, v.minor),
        point_format: format_number,
        record_bytes: record_len,
        extra_bytes: format.extra_bytes,
        compressed: format.is_compressed,
        points: header.number_of_points(),
        time_base: match header.gps_time_type() {
            las::GpsTimeType::Standard => LasTimeBase::AdjustedStandard,
            las::GpsTimeType::Week => LasTimeBase::WeekSeconds,
        },
        file_source_id: header.file_source_id(),
        scale: [t.x.scale, t.y.scale, t.z.scale],
        offset: [t.x.offset, t.y.offset, t.z.offset],
        bounds: [[b.min.x, b.min.y, b.min.z], [b.max.x, b.max.y, b.max.z]],
        system_identifier: header.system_identifier().to_string(),
        generating_software: header.generating_software().to_string(),
        vlrs: header.vlrs().len(),
        evlrs: header.evlrs().len(),
    };
    Ok((summary, layout))
}

/// Most bytes of records one [`LasLineReader::read_chunk`] reads: the buffer is sized before
/// the points are read, and a LAZ file's point count and record length are not bounded by its
/// size (a corrupt header would ask for gigabytes).
pub const CHUNK_MAX_BYTES: usize = 64 << 20;

/// How many records one chunk asked for `max` of them reads: at least one, and no more than
/// fit in [`CHUNK_MAX_BYTES`].
fn chunk_points(max: usize, record_bytes: usize) -> usize {
    max.clamp(1, (CHUNK_MAX_BYTES / record_bytes.max(1)).max(1))
}

/// Reads a LAS/LAZ line's records in chunks.
pub struct LasLineReader {
    file: String,
    reader: Reader,
    header: las::Header,
    summary: LasLineHeader,
    layout: RecordLayout,
    points_read: u64,
}

fn las_error(file: &str, place: Place, e: las::Error) -> FormatError {
    FormatError::Invalid {
        file: file.to_string(),
        place,
        message: e.to_string(),
    }
}

impl LasLineReader {
    /// Opens a LAS or LAZ file; refuses one whose points carry no GPS time.
    pub fn open(path: &Path) -> Result<LasLineReader, FormatError> {
        Self::open_named(path, &path.display().to_string())
    }

    /// [`LasLineReader::open`], naming the file `file` in errors (an upload's name rather than
    /// the path it is stored at).
    pub fn open_named(path: &Path, file: &str) -> Result<LasLineReader, FormatError> {
        let file = file.to_string();
        let f = crate::blobs::input::Input::open(path).map_err(|source| FormatError::Io {
            file: file.clone(),
            source,
        })?;
        let size_bytes = f.len().ok();
        let reader = Self::from_file(&file, f)?;
        // an uncompressed file must hold every record its header counts
        if let (Some(size), false) = (size_bytes, reader.summary.compressed) {
            let raw = reader
                .header
                .clone()
                .into_raw()
                .map_err(|e| las_error(&file, Place::field("header"), e))?;
            let start = u64::from(raw.offset_to_point_data);
            let len = reader.summary.record_bytes as u64;
            let whole = size.saturating_sub(start) / len.max(1);
            if whole < reader.summary.points {
                return Err(FormatError::Invalid {
                    file,
                    place: Place::byte_field(start + whole * len, &format!("point {whole}")),
                    message: format!(
                        "the file ends inside point {whole} ({size} bytes), but the header counts {} points (truncated?)",
                        reader.summary.points
                    ),
                });
            }
        }
        Ok(reader)
    }

    /// Opens an already opened file, named `file` in errors.
    pub fn from_file(
        file: &str,
        mut f: crate::blobs::input::Input,
    ) -> Result<LasLineReader, FormatError> {
        check_extents(file, &mut f)?;
        let reader = Reader::new(StackBound(BufReader::with_capacity(4 << 20, f)))
            .map_err(|e| las_error(file, Place::field("header"), e))?;
        let header = reader.header().clone();
        let (summary, layout) = line_header(file, &header)?;
        Ok(LasLineReader {
            file: file.to_string(),
            reader,
            header,
            summary,
            layout,
            points_read: 0,
        })
    }

    pub fn file(&self) -> &str {
        &self.file
    }

    pub fn header(&self) -> &las::Header {
        &self.header
    }

    pub fn summary(&self) -> &LasLineHeader {
        &self.summary
    }

    pub fn layout(&self) -> RecordLayout {
        self.layout
    }

    /// Points read so far: the index of the next point.
    pub fn points_read(&self) -> u64 {
        self.points_read
    }

    /// An empty chunk buffer of this file's format.
    pub fn new_chunk(&self) -> PointData {
        PointDataBuilder::new().for_header(&self.header).build()
    }

    /// Reads up to `max` records into `out` (its contents replaced), fewer where `max` records
    /// would take more than [`CHUNK_MAX_BYTES`]; returns how many, 0 at the end. A file that
    /// ends before the header's point count, or a LAZ chunk that does not decompress, is an
    /// error naming the first point not read.
    pub fn read_chunk(&mut self, out: &mut PointData, max: usize) -> Result<usize, FormatError> {
        let left = self.summary.points - self.points_read;
        if left == 0 {
            out.resize_for(0);
            return Ok(0);
        }
        let want = left.min(chunk_points(max, self.summary.record_bytes) as u64);
        let place = Place::field(&format!("point {}", self.points_read));
        let _armed = laz_checks::arm_stack_bound();
        let n = self.reader.fill_points(want, out).map_err(|e| {
            let message = match &e {
                las::Error::Io(io) if io.kind() == std::io::ErrorKind::UnexpectedEof => format!(
                    "the file ends before the {} points its header counts (truncated?)",
                    self.summary.points
                ),
                _ => format!("{e} (the header counts {} points)", self.summary.points),
            };
            FormatError::Invalid {
                file: self.file.clone(),
                place: place.clone(),
                message,
            }
        })?;
        if n == 0 {
            return Err(FormatError::Invalid {
                file: self.file.clone(),
                place,
                message: format!(
                    "no more points, but the header counts {}",
                    self.summary.points
                ),
            });
        }
        self.points_read += n;
        Ok(n as usize)
    }

    /// Reads the whole file once for the span of its GPS times and the point source IDs:
    /// `(first_time, [min, max] time, the one source ID of every point or None when mixed)`.
    /// A non-finite time is an error naming its point.
    pub fn scan_times(mut self) -> Result<LineTimes, FormatError> {
        let mut chunk = self.new_chunk();
        let layout = self.layout;
        let mut span: Option<[f64; 2]> = None;
        let mut source: Option<Option<u16>> = None;
        let mut first: Option<f64> = None;
        let mut sorted = true;
        let mut previous = f64::NEG_INFINITY;
        loop {
            let start = self.points_read;
            let n = self.read_chunk(&mut chunk, 1 << 18)?;
            if n == 0 {
                break;
            }
            for (k, rec) in chunk
                .raw_bytes()
                .chunks_exact(layout.record_len)
                .enumerate()
            {
                let t = layout.gps_time_s(rec);
                if !t.is_finite() {
                    return Err(FormatError::NonFinite {
                        file: self.file.clone(),
                        place: Place::field(&format!("point {}, GPS time", start + k as u64)),
                        value: t,
                    });
                }
                first.get_or_insert(t);
                sorted &= t >= previous;
                previous = t;
                span = Some(match span {
                    None => [t, t],
                    Some([a, b]) => [a.min(t), b.max(t)],
                });
                let id = layout.point_source_id(rec);
                source = Some(match source {
                    None => Some(id),
                    Some(Some(s)) if s == id => Some(s),
                    Some(_) => None,
                });
            }
        }
        Ok(LineTimes {
            first_s: first,
            span_s: span,
            point_source_id: source.flatten(),
            time_sorted: sorted,
            points: self.points_read,
        })
    }
}

/// Checks, before the `las` crate reads a file, the sizes it takes on trust from the header:
/// the points' extent (offset to point data plus count times record length) must be a file
/// offset, the first EVLR must end inside the file, and a LAZ file's chunk table, items and
/// chunks must agree with its bytes ([`laz_checks`]). The crate would otherwise overflow,
/// allocate what a corrupt header says (ending the process), or panic. Leaves `f` at its
/// start; a header the crate cannot read at all is left for it to name.
fn check_extents(file: &str, f: &mut crate::blobs::input::Input) -> Result<(), FormatError> {
    let size_bytes = f.len().map_err(io_error(file))?;
    let raw = las::raw::Header::read_from(BufReader::new(&mut *f));
    if let Ok(raw) = raw {
        let legacy_points = u64::from(raw.number_of_point_records);
        let (points, points_at) = match raw.large_file {
            Some(large) if legacy_points == 0 => (large.number_of_point_records, 247),
            _ => (legacy_points, 107),
        };
        let record_bytes = u64::from(raw.point_data_record_length);
        let points_start_bytes = u64::from(raw.offset_to_point_data);
        if points
            .checked_mul(record_bytes)
            .and_then(|b| b.checked_add(points_start_bytes))
            .is_none()
        {
            return Err(invalid(
                file,
                Place::byte_field(points_at, "number of point records"),
                format!(
                    "{points} points of {record_bytes} bytes from byte {points_start_bytes} run past \
                     any file's end"
                ),
            ));
        }
        if let Some(evlr) = raw.evlr {
            check_first_evlr(file, f, evlr.start_of_first_evlr, size_bytes)?;
        }
        if raw.point_data_record_format & 0x80 != 0 {
            let laz = laz_checks::LazFile {
                // the las crate reads the VLRs after the fields of the file's version (and
                // any padding), whatever a smaller header size says
                vlrs_at: u64::from(raw.header_size.max(raw.version.header_size())),
                vlrs: raw.number_of_variable_length_records,
                points_start_bytes,
                record_bytes,
                points,
                size_bytes,
            };
            laz_checks::check(file, f, &laz)?;
        }
    }
    f.seek(SeekFrom::Start(0)).map_err(io_error(file))?;
    Ok(())
}

/// The first EVLR's record length (`u64` at byte 20 of its 60-byte header) against the bytes
/// the file has after that header.
fn check_first_evlr(
    file: &str,
    f: &mut crate::blobs::input::Input,
    start_bytes: u64,
    size_bytes: u64,
) -> Result<(), FormatError> {
    let Some(length_at) = start_bytes.checked_add(20) else {
        return Ok(());
    };
    let Some(length_bytes) = u64_at(file, f, length_at)? else {
        return Ok(());
    };
    let left_bytes = size_bytes.saturating_sub(start_bytes.saturating_add(60));
    if length_bytes > left_bytes {
        return Err(invalid(
            file,
            Place::byte_field(length_at, "EVLR record length after header"),
            format!(
                "{length_bytes} bytes, but the file holds {left_bytes} bytes after the header of \
                 the EVLR at byte {start_bytes}"
            ),
        ));
    }
    Ok(())
}

/// Writes a re-georeferenced line: the input's header, VLRs and EVLRs, its records as patched
/// by the caller (only X, Y, Z, the scan angle and, where the time offset changed, the GPS time),
/// LAS or LAZ whatever the input was. The header's bounds and counts are computed from the
/// records written; the generating software becomes lidarmill's. Written to `<name>.partial`
/// and renamed by [`LasLineWriter::finish`]; dropped unfinished, it removes its partial file.
pub struct LasLineWriter {
    writer: Option<las::Writer<BackgroundFile>>,
    final_path: PathBuf,
    partial_path: PathBuf,
    points_written: u64,
}

impl LasLineWriter {
    /// Creates `<path>.partial` with `input`'s header; LAZ when `compress`.
    pub fn create(path: &Path, input: &las::Header, compress: bool) -> Result<Self, LasError> {
        let las_err = |source| LasError::Las {
            file: path.display().to_string(),
            source,
        };
        let mut builder = las::Builder::from(input.clone());
        builder.point_format.is_compressed = compress;
        // the LAZ VLR describes the compressed stream: the writer adds its own when compressing
        builder
            .vlrs
            .retain(|v| !v.user_id.eq_ignore_ascii_case("laszip encoded"));
        builder.generating_software = format!("lidarmill {}", env!("CARGO_PKG_VERSION"));
        let header = builder.into_header().map_err(las_err)?;
        let mut partial = path.as_os_str().to_owned();
        partial.push(".partial");
        let partial_path = PathBuf::from(partial);
        let file = File::create(&partial_path).map_err(|source| LasError::Io {
            file: partial_path.display().to_string(),
            source,
        })?;
        let writer = las::Writer::new(BackgroundFile::new(file), header).map_err(las_err)?;
        Ok(LasLineWriter {
            writer: Some(writer),
            final_path: path.to_path_buf(),
            partial_path,
            points_written: 0,
        })
    }

    /// Appends records (in the input's format).
    pub fn write(&mut self, records: &PointData) -> Result<(), LasError> {
        if let Some(w) = self.writer.as_mut() {
            w.write_points(records).map_err(|source| LasError::Las {
                file: self.final_path.display().to_string(),
                source,
            })?;
            self.points_written += records.len() as u64;
        }
        Ok(())
    }

    /// Closes the file, writes the final header and renames it into place.
    pub fn finish(mut self) -> Result<LasSummary, LasError> {
        let file = self.final_path.display().to_string();
        let mut bounds_m = None;
        if let Some(mut w) = self.writer.take() {
            let las_err = |source| LasError::Las {
                file: file.clone(),
                source,
            };
            w.close().map_err(las_err)?;
            if self.points_written > 0 {
                let b = w.header().bounds();
                bounds_m = Some([[b.min.x, b.min.y, b.min.z], [b.max.x, b.max.y, b.max.z]]);
            }
            let inner = w.into_inner().map_err(las_err)?;
            inner.finish().map_err(|source| LasError::Io {
                file: file.clone(),
                source,
            })?;
        }
        std::fs::rename(&self.partial_path, &self.final_path)
            .map_err(|source| LasError::Io { file, source })?;
        Ok(LasSummary {
            points: self.points_written,
            bounds_m,
        })
    }
}

impl Drop for LasLineWriter {
    fn drop(&mut self) {
        if self.writer.is_some() {
            self.writer = None;
            let _ = std::fs::remove_file(&self.partial_path);
        }
    }
}

/// The times and line id of a whole file ([`LasLineReader::scan_times`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct LineTimes {
    pub first_s: Option<f64>,
    /// `[min, max]` GPS time in the file's time base (s).
    pub span_s: Option<[f64; 2]>,
    /// The point source ID when every point has the same one.
    pub point_source_id: Option<u16>,
    /// Whether the times never decrease in file order.
    pub time_sorted: bool,
    pub points: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(name: &str) -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/data/las")
            .join(name)
    }

    /// An input the fuzz targets found (or one made beside them), `fuzz/regressions/<name>`.
    fn regression(name: &str) -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("fuzz/regressions")
            .join(name)
    }

    fn open_error(path: &Path) -> String {
        match LasLineReader::open(path) {
            Ok(_) => panic!("{} opens", path.display()),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn a_point_count_whose_extent_overflows_is_refused_naming_the_count() {
        // found by fuzz/fuzz_targets/info.rs: the las crate multiplied the count by the record
        // length unchecked (a panic with overflow checks, a wrapped offset without)
        let path = regression("point_count_5566821054878080304.las");
        assert_eq!(
            open_error(&path),
            format!(
                "{}: byte 247, number of point records: 5566821054878080304 points of 30 bytes \
                 from byte 909 run past any file's end",
                path.display()
            )
        );
    }

    #[test]
    fn an_evlr_longer_than_the_file_is_refused_before_it_is_allocated() {
        // found by fuzz/fuzz_targets/las_lines.rs: the las crate allocated the EVLR's stated
        // length (8.7e18 bytes), which ends the process
        let path = regression("evlr_length_8742366921772592745.las");
        assert_eq!(
            open_error(&path),
            format!(
                "{}: byte 1023, EVLR record length after header: 8742366921772592745 bytes, but \
                 the file holds 157 bytes after the header of the EVLR at byte 1003",
                path.display()
            )
        );
        // the same EVLR at its true length reads
        let r = LasLineReader::open(&data("simple1_4.las")).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(r.summary().evlrs, 1);
    }

    #[test]
    fn a_laz_header_counting_millions_of_long_records_is_refused_before_a_buffer_is_sized() {
        // found by fuzz/fuzz_targets/las_lines.rs: 4608833 points of 19484 bytes in 512 bytes of
        // LAZ; a chunk of 2^18 of them was a 5.1 GB buffer, allocated before decompressing. Its
        // items make 28 bytes of the 19484: refused at the header
        let path = regression("laz_4608833_points_of_19484_bytes.laz");
        assert_eq!(
            open_error(&path),
            format!(
                "{}: laszip encoded VLR, items: the items add up to 28 bytes, but the point \
                 records are 19484 bytes",
                path.display()
            )
        );
    }

    #[test]
    fn a_chunk_of_long_records_is_cut_to_its_byte_bound() {
        // what keeps a file whose items do match its long records from a 5.1 GB buffer
        assert_eq!(chunk_points(1 << 18, 19484), CHUNK_MAX_BYTES / 19484);
        assert!(chunk_points(1 << 18, 19484) * 19484 <= CHUNK_MAX_BYTES);
        assert_eq!(chunk_points(1 << 18, 30), 1 << 18);
        assert_eq!(chunk_points(0, 30), 1);
        assert_eq!(chunk_points(10, usize::MAX), 1);
        assert_eq!(chunk_points(10, 0), 10);
    }

    #[test]
    fn laz_items_that_do_not_fit_the_point_record_are_refused() {
        // found by fuzz/fuzz_targets/info.rs: a Point10 item of 18 bytes (it is 20) made the
        // LAZ decompressor panic splitting the record
        let path = regression("laz_point10_item_of_18_bytes.laz");
        assert_eq!(
            open_error(&path),
            format!(
                "{}: laszip encoded VLR, item 0: an item of type 6 is 20 bytes, not 18",
                path.display()
            )
        );
    }

    #[test]
    fn a_laz_chunk_table_counting_more_chunks_than_bytes_is_refused() {
        // the LAZ reader reserves memory for every chunk the table counts
        let path = regression("chunk_count_4294967295.laz");
        assert_eq!(
            open_error(&path),
            format!(
                "{}: byte 1151, LAZ chunk table, number of chunks: 4294967295 chunks, but the \
                 compressed points before the chunk table at byte 1147 hold 136 bytes (each \
                 chunk starts with a point of 30 bytes)",
                path.display()
            )
        );
        // the file it was made from, with its one chunk, reads whole
        let mut r =
            LasLineReader::open(&regression("six_points.laz")).unwrap_or_else(|e| panic!("{e}"));
        assert!(r.summary().compressed);
        let mut chunk = r.new_chunk();
        let mut points = 0;
        while let Some(n) = r
            .read_chunk(&mut chunk, 4)
            .map(|n| (n > 0).then_some(n))
            .unwrap_or_else(|e| panic!("{e}"))
        {
            points += n;
        }
        assert_eq!(points, 6);
    }

    #[test]
    fn a_laz_without_point_items_is_refused_before_the_las_crate_reads_it() {
        // found by fuzz/fuzz_targets/info.rs: the laz crate `expect`s an item inside
        // `las::Reader::new` (a panic)
        let path = regression("laz_without_items.laz");
        assert_eq!(
            open_error(&path),
            format!(
                "{}: byte 399, laszip encoded VLR, number of items: 0 items: a LAZ point record \
                 is made of at least one item",
                path.display()
            )
        );
    }

    #[test]
    fn a_laz_1_4_layer_larger_than_its_file_is_refused_before_it_is_allocated() {
        // found by fuzz/fuzz_targets/las_lines.rs: the layered decompressor resized a buffer to
        // the first chunk's stated layer sizes (4 GB in a file of 1.2 kB) before reading them
        let path = regression("laz14_layer_of_4093640713_bytes.laz");
        assert_eq!(
            open_error(&path),
            format!(
                "{}: byte 1045, LAZ chunk 0, layer sizes: the 9 layers of the chunk at byte 1011 \
                 add up to 4102701451 bytes, but 66 bytes are left before the chunk table at \
                 byte 1147",
                path.display()
            )
        );
    }

    #[test]
    fn a_laz_1_4_header_shorter_than_its_version_is_checked_where_the_las_crate_reads_its_vlrs() {
        // found by fuzz/fuzz_targets/las_lines.rs: a LAS 1.4 header giving its size as 374
        // bytes; the las crate reads the VLRs after the 375 bytes of 1.4's fields, and the
        // checks, reading them from byte 374, missed the layer sizes it then allocated (2.2 GB)
        let path = regression("laz14_header_of_374_bytes.laz");
        assert_eq!(
            open_error(&path),
            format!(
                "{}: byte 1045, LAZ chunk 0, layer sizes: the 9 layers of the chunk at byte 1011 \
                 add up to 2191130690 bytes, but 66 bytes are left before the chunk table at \
                 byte 1147",
                path.display()
            )
        );
    }

    /// What reading a whole file gives: its times, or the error.
    fn read_whole(path: &Path) -> String {
        LasLineReader::open(path)
            .and_then(|r| r.scan_times())
            .map(|t| format!("read whole: {t:?}"))
            .unwrap_or_else(|e| e.to_string())
    }

    #[test]
    fn laz_streams_that_break_the_decoders_invariants_read_to_an_answer() {
        // found by fuzz/fuzz_targets/info.rs and las_lines.rs with the laz crate's overflow
        // checks and debug assertions on: a GPS time difference that wraps, and arithmetic
        // decoder symbols past 16 bits; the decoders wrap and truncate, as LASzip's do
        let path = regression("laz_gps_time_diff_that_wraps.laz");
        assert_eq!(
            read_whole(&path),
            format!(
                "{}: point 0: IoError: failed to fill whole buffer (the header counts 1536 points)",
                path.display()
            )
        );
        let path = regression("laz_arithmetic_symbol_past_16_bits.laz");
        assert_eq!(
            read_whole(&path),
            format!(
                "{}: point 0: IoError: failed to fill whole buffer (the header counts 4294574086 \
                 points)",
                path.display()
            )
        );
        // decoded to values, as LASzip would: the 159 points its header counts
        let path = regression("laz_arithmetic_symbol_past_16_bits_2.laz");
        assert_eq!(
            read_whole(&path),
            "read whole: LineTimes { first_s: Some(84340160.0), span_s: Some([0.0, \
             84340209.32611328]), point_source_id: None, time_sorted: false, points: 159 }"
        );
    }

    #[test]
    fn a_laz_whose_gps_times_switch_sequence_without_end_is_refused_before_the_stack_overflows() {
        // found by fuzz/fuzz_targets/las_lines.rs and info.rs: the laz crate's GPS time decoder
        // called itself for each of some 100 000 "switch sequence" symbols and overflowed the
        // stack, which aborts the process (a service's worker, or the upload validator of serve)
        let path = regression("laz_gps_times_switching_sequence_without_end.laz");
        let e = read_whole(&path);
        assert!(
            e.starts_with(&format!("{}: point ", path.display()))
                && e.contains(
                    "the LAZ decoder recursed past 256 KiB of stack: its GPS times switch \
                     sequence without end (a corrupt chunk)"
                ),
            "{e}"
        );
    }

    #[test]
    fn a_laz_1_4_line_of_several_chunks_reads_whole_and_a_bad_layer_size_in_a_later_chunk_is_refused()
     {
        // simple1_4.las (format 7) repeated to 120 001 points: three layered chunks of at most
        // 50 000 points, the laz crate's default
        let mut r = LasLineReader::open(&data("simple1_4.las")).unwrap_or_else(|e| panic!("{e}"));
        let mut chunk = r.new_chunk();
        let n = r
            .read_chunk(&mut chunk, 1 << 20)
            .unwrap_or_else(|e| panic!("{e}"));
        let record_len = r.layout().record_len;
        let records = chunk.raw_bytes()[..n * record_len].to_vec();
        let path = crate::formats::test_support::temp_path("chunks.laz");
        let mut w =
            LasLineWriter::create(&path, r.header(), true).unwrap_or_else(|e| panic!("{e}"));
        let mut written = 0;
        while written < 120_001 {
            let take = n.min(120_001 - written);
            let mut part = r.new_chunk();
            part.resize_for(take)
                .copy_from_slice(&records[..take * record_len]);
            w.write(&part).unwrap_or_else(|e| panic!("{e}"));
            written += take;
        }
        w.finish().unwrap_or_else(|e| panic!("{e}"));
        let mut laz = LasLineReader::open(&path).unwrap_or_else(|e| panic!("{e}"));
        assert!(laz.summary().compressed);
        let mut back = laz.new_chunk();
        let mut read = 0;
        loop {
            let got = laz
                .read_chunk(&mut back, 7_777)
                .unwrap_or_else(|e| panic!("{e}"));
            if got == 0 {
                break;
            }
            for (k, rec) in back.raw_bytes().chunks_exact(record_len).enumerate() {
                let i = (read + k) % n;
                assert_eq!(
                    rec,
                    &records[i * record_len..(i + 1) * record_len],
                    "point {}",
                    read + k
                );
            }
            read += got;
        }
        assert_eq!(read, 120_001);
        // the second chunk's first layer made 2 GB larger: refused at its byte
        let mut bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{e}"));
        let _ = std::fs::remove_file(&path);
        let raw = las::raw::Header::read_from(&bytes[..]).unwrap_or_else(|e| panic!("{e}"));
        let start = raw.offset_to_point_data as usize;
        let mut at = [0u8; 8];
        at.copy_from_slice(&bytes[start..start + 8]);
        let table_at = u64::from_le_bytes(at);
        let mut cursor = std::io::Cursor::new(&bytes[table_at as usize..]);
        let table =
            laz::laszip::ChunkTable::read(&mut cursor, false).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(table.len(), 3);
        let second = start + 8 + table.as_ref()[0].byte_count as usize;
        let sizes_at = second + record_len + 4;
        let mut size = [0u8; 4];
        size.copy_from_slice(&bytes[sizes_at..sizes_at + 4]);
        let bad = u32::from_le_bytes(size).wrapping_add(1 << 31);
        bytes[sizes_at..sizes_at + 4].copy_from_slice(&bad.to_le_bytes());
        let cut = crate::formats::test_support::temp_file("bad_layer.laz", &bytes);
        let e = open_error(&cut);
        let _ = std::fs::remove_file(&cut);
        let stated: u64 = bytes[sizes_at..sizes_at + 40]
            .chunks_exact(4)
            .map(|b| u64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])))
            .sum();
        let room = table_at - (sizes_at as u64 + 40);
        assert_eq!(
            e,
            format!(
                "{}: byte {sizes_at}, LAZ chunk 1, layer sizes: the 10 layers of the chunk at \
                 byte {second} add up to {stated} bytes, but {room} bytes are left before the \
                 chunk table at byte {table_at}",
                cut.display()
            )
        );
    }

    #[test]
    fn a_laz_of_variable_chunks_whose_table_holds_fewer_points_than_its_header_is_refused() {
        // the decompressor looks every chunk up in the table and would index past its end (a
        // panic); simple1_4.las written with a laszip VLR of variable chunks (one chunk), read
        // whole, then with its header counting 1.5 times its points
        let r = LasLineReader::open(&data("simple1_4.las")).unwrap_or_else(|e| panic!("{e}"));
        let header = r.header().clone();
        let points = r.summary().points;
        let mut records = r.new_chunk();
        let mut r = r;
        let n = r
            .read_chunk(&mut records, 1 << 20)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(n as u64, points);
        let format = header.point_format();
        let vlr = laz::LazVlrBuilder::default()
            .with_point_format(
                format.to_u8().unwrap_or_else(|e| panic!("{e}")),
                format.extra_bytes,
            )
            .unwrap_or_else(|e| panic!("{e}"))
            .with_variable_chunk_size()
            .build();
        let mut data_bytes = Vec::new();
        vlr.write_to(&mut data_bytes)
            .unwrap_or_else(|e| panic!("{e}"));
        let mut builder = las::Builder::from(header);
        builder.point_format.is_compressed = true;
        builder.vlrs.insert(
            0,
            las::Vlr {
                user_id: "laszip encoded".to_string(),
                record_id: 22204,
                description: "variable chunks".to_string(),
                data: data_bytes,
            },
        );
        let header = builder.into_header().unwrap_or_else(|e| panic!("{e}"));
        let path = crate::formats::test_support::temp_path("variable.laz");
        {
            let file = File::create(&path).unwrap_or_else(|e| panic!("{e}"));
            let mut w = las::Writer::new(std::io::BufWriter::new(file), header)
                .unwrap_or_else(|e| panic!("{e}"));
            for p in records.points() {
                w.write_point(p.unwrap_or_else(|e| panic!("{e}")))
                    .unwrap_or_else(|e| panic!("{e}"));
            }
            w.close().unwrap_or_else(|e| panic!("{e}"));
        }
        let mut laz = LasLineReader::open(&path).unwrap_or_else(|e| panic!("{e}"));
        let mut back = laz.new_chunk();
        assert_eq!(
            laz.read_chunk(&mut back, 1 << 20)
                .unwrap_or_else(|e| panic!("{e}")) as u64,
            points
        );
        let mut bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{e}"));
        let _ = std::fs::remove_file(&path);
        let more = points * 3 / 2;
        bytes[247..255].copy_from_slice(&more.to_le_bytes());
        if bytes[107..111] != [0; 4] {
            bytes[107..111].copy_from_slice(&(more as u32).to_le_bytes());
        }
        let raw = las::raw::Header::read_from(&bytes[..]).unwrap_or_else(|e| panic!("{e}"));
        let start = raw.offset_to_point_data as usize;
        let mut at = [0u8; 8];
        at.copy_from_slice(&bytes[start..start + 8]);
        let table_at = u64::from_le_bytes(at);
        let more_path = crate::formats::test_support::temp_file("variable_more.laz", &bytes);
        let e = open_error(&more_path);
        let _ = std::fs::remove_file(&more_path);
        assert_eq!(
            e,
            format!(
                "{}: byte {}, LAZ chunk table, number of chunks: 1 chunks of {points} points in \
                 all, but the header counts {more} points",
                more_path.display(),
                table_at + 4
            )
        );
    }

    #[test]
    fn a_las_1_2_format_3_file_reads_with_its_times_and_returns() {
        let mut r = LasLineReader::open(&data("simple.las")).unwrap_or_else(|e| panic!("{e}"));
        let s = r.summary().clone();
        assert_eq!(
            (s.version.as_str(), s.point_format, s.points),
            ("1.2", 3, 1065)
        );
        let mut chunk = r.new_chunk();
        let n = r
            .read_chunk(&mut chunk, 100)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(n, 100);
        // the layout's decoding agrees with the las crate's own accessors
        let layout = r.layout();
        let ours: Vec<(f64, u8, u8, u16)> = chunk
            .raw_bytes()
            .chunks_exact(layout.record_len)
            .map(|rec| {
                let (rn, nr) = layout.returns(rec);
                (layout.gps_time_s(rec), rn, nr, layout.intensity(rec))
            })
            .collect();
        let theirs: Vec<(f64, u8, u8, u16)> = chunk
            .points()
            .map(|p| {
                let p = p.unwrap_or_else(|e| panic!("{e}"));
                (
                    p.gps_time.unwrap_or(f64::NAN),
                    p.return_number,
                    p.number_of_returns,
                    p.intensity,
                )
            })
            .collect();
        assert_eq!(ours, theirs);
        let times = r.scan_times().unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(times.points, 1065);
        assert!(times.span_s.is_some_and(|[a, b]| a <= b));
    }

    #[test]
    fn a_las_1_4_format_7_file_decodes_like_the_las_crate() {
        let mut r = LasLineReader::open(&data("simple1_4.las")).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(r.summary().point_format, 7);
        let mut chunk = r.new_chunk();
        r.read_chunk(&mut chunk, 1000)
            .unwrap_or_else(|e| panic!("{e}"));
        let layout = r.layout();
        for (rec, p) in chunk
            .raw_bytes()
            .chunks_exact(layout.record_len)
            .zip(chunk.points())
        {
            let p = p.unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(layout.gps_time_s(rec), p.gps_time.unwrap_or(f64::NAN));
            assert_eq!(layout.returns(rec), (p.return_number, p.number_of_returns));
            assert!((layout.scan_angle_deg(rec) - p.scan_angle).abs() < 1e-4);
            assert_eq!(layout.point_source_id(rec), p.point_source_id);
        }
    }

    #[test]
    fn a_truncated_las_is_refused_naming_the_first_point_not_read() {
        let bytes = std::fs::read(data("simple.las")).unwrap_or_else(|e| panic!("{e}"));
        let dir = std::env::temp_dir().join(format!("lidarmill-las-trunc-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{e}"));
        let path = dir.join("cut.las");
        std::fs::write(&path, &bytes[..bytes.len() - 5000]).unwrap_or_else(|e| panic!("{e}"));
        let e = LasLineReader::open(&path)
            .map(|_| ())
            .map_err(|e| e.to_string());
        let _ = std::fs::remove_dir_all(&dir);
        let message = e.err().unwrap_or_default();
        // 5000 bytes of 34-byte records: the file ends inside point 1065 - 148 = 917
        assert!(
            message.contains("cut.las") && message.contains("point 917"),
            "{message}"
        );
        assert!(message.contains("1065 points"), "{message}");
    }

    #[test]
    fn formats_without_gps_time_have_no_layout() {
        assert_eq!(RecordLayout::new(0, 20), None);
        assert_eq!(RecordLayout::new(2, 26), None);
        assert!(RecordLayout::new(6, 30).is_some());
        assert_eq!(RecordLayout::new(6, 29), None, "shorter than the format");
    }
}
