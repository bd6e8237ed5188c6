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
use super::{FormatError, Place};
use las::{PointData, PointDataBuilder, Reader};
use serde::Serialize;
use std::fs::File;
use std::io::BufReader;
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
        let f = File::open(path).map_err(|source| FormatError::Io {
            file: file.clone(),
            source,
        })?;
        let size_bytes = f.metadata().map(|m| m.len()).ok();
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
    pub fn from_file(file: &str, f: File) -> Result<LasLineReader, FormatError> {
        let reader = Reader::new(BufReader::with_capacity(4 << 20, f))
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

    /// Reads up to `max` records into `out` (its contents replaced); returns how many, 0 at the
    /// end. A file that ends before the header's point count, or a LAZ chunk that does not
    /// decompress, is an error naming the first point not read.
    pub fn read_chunk(&mut self, out: &mut PointData, max: usize) -> Result<usize, FormatError> {
        let left = self.summary.points - self.points_read;
        if left == 0 {
            out.resize_for(0);
            return Ok(0);
        }
        let want = left.min(max.max(1) as u64);
        let place = Place::field(&format!("point {}", self.points_read));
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
