//! LAS/LAZ output (FORMATS.md section 7).
//!
//! LAS 1.4 point data record format 6 by default, or LAS 1.2 format 1 for old software; LAZ when
//! the output name ends in `.laz`. Coordinates at a scale of 0.001 m with offsets near the data,
//! GPS time as adjusted standard GPS time (GPS seconds since 1980-01-06 minus 1e9; global
//! encoding bit 0 set), the output CRS as an OGC WKT VLR (LAS 1.4; global encoding bit 4 set) or
//! as a GeoTIFF key directory naming the EPSG code (LAS 1.2, which has no WKT), `point_source_id`
//! the strip number, scan angle, intensity, return number and count, scan direction and edge of
//! flight line.
//!
//! Records are encoded in bulk into a byte slab and handed to the `las` crate's
//! [`las::Writer::write_points`], which updates the header's bounds and counts from the slab.
//! The file is written under `<name>.partial` and renamed when [`LasStripWriter::finish`]
//! closes it, so a reader never sees half a file.

use crate::georef::GeorefPoint;
use las::{Builder, PointDataBuilder, Transform, Vector, Vlr};
use rayon::prelude::*;
use std::fs::File;
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{SyncSender, sync_channel};
use std::thread::JoinHandle;

/// LAS coordinate scale (m).
pub const LAS_SCALE_M: f64 = 0.001;
/// Seconds from the GPS epoch at which adjusted standard GPS time is zero.
pub const ADJUSTED_GPS_OFFSET_S: f64 = 1.0e9;
/// Seconds in a GPS week.
pub const GPS_WEEK_S: f64 = 604_800.0;

/// Errors of LAS writing.
#[derive(Debug, thiserror::Error)]
pub enum LasError {
    #[error("{file}: {source}")]
    Io {
        file: String,
        source: std::io::Error,
    },
    #[error("{file}: {source}")]
    Las { file: String, source: las::Error },
    /// LAS 1.2 names the CRS by an EPSG code in its GeoTIFF keys; this CRS has none.
    #[error(
        "{file}: LAS 1.2 names its CRS by EPSG code (GeoTIFF keys) and {crs:?} has none; write LAS 1.4, which carries the CRS as WKT"
    )]
    NoEpsgCode { file: String, crs: String },
    #[error(
        "{file}: point at E {easting_m:.3} N {northing_m:.3} h {h_m:.3} does not fit the LAS integer range around the offsets"
    )]
    OutOfRange {
        file: String,
        easting_m: f64,
        northing_m: f64,
        h_m: f64,
    },
}

/// Which LAS flavour to write.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum LasFlavor {
    /// LAS 1.4, point data record format 6 (the default).
    #[default]
    Las14Format6,
    /// LAS 1.2, point data record format 1, for old software.
    Las12Format1,
}

/// What the header needs to know before the first point.
#[derive(Clone, Debug)]
pub struct LasOptions {
    pub flavor: LasFlavor,
    /// OGC WKT of the output CRS (LAS 1.4) ...
    pub crs_wkt: String,
    /// ... and its EPSG code (GeoTIFF keys of LAS 1.2, which cannot be written without one).
    pub crs_epsg: Option<u16>,
    /// Coordinate offsets (m); choose them near the data.
    pub offset_m: [f64; 3],
    /// The strip number.
    pub point_source_id: u16,
    /// Added to each point's time to give adjusted standard GPS time (s).
    pub to_adjusted_gps_time_s: f64,
    /// Append two `f32` extra bytes per point, `sigma_horizontal_m` and `sigma_vertical_m`
    /// (LAS 1.4 only), described by an extra bytes VLR (user id `LASF_Spec`, record id 4).
    pub tpu_extra_bytes: bool,
}

/// Bytes of the two TPU extra fields.
pub const TPU_EXTRA_BYTES: u16 = 8;

/// One LAS 1.4 extra bytes descriptor (R15 table 24, 192 bytes): an `f32` (data type 9) with
/// its name and description, no options.
fn extra_bytes_descriptor(name: &str, description: &str) -> [u8; 192] {
    let mut d = [0u8; 192];
    d[2] = 9; // float
    d[3] = 0; // options: no no_data, min, max, scale or offset
    let n = name.as_bytes();
    d[4..4 + n.len().min(32)].copy_from_slice(&n[..n.len().min(32)]);
    let t = description.as_bytes();
    d[160..160 + t.len().min(32)].copy_from_slice(&t[..t.len().min(32)]);
    d
}

/// The extra bytes VLR of the TPU fields.
pub fn tpu_extra_bytes_vlr() -> Vlr {
    let mut data = Vec::with_capacity(384);
    data.extend_from_slice(&extra_bytes_descriptor(
        "sigma_horizontal_m",
        "TPU horizontal 1-sigma (m)",
    ));
    data.extend_from_slice(&extra_bytes_descriptor(
        "sigma_vertical_m",
        "TPU vertical 1-sigma (m)",
    ));
    Vlr {
        user_id: "LASF_Spec".to_string(),
        record_id: 4,
        description: "Extra Bytes Record".to_string(),
        data,
    }
}

/// Encodes points into LAS records of one file's layout.
#[derive(Clone, Copy, Debug)]
struct RecordEncoder {
    flavor: LasFlavor,
    offset_m: [f64; 3],
    source_id: u16,
    to_adjusted_gps_time_s: f64,
    record_len: usize,
    /// Where the extra bytes (the TPU sigmas) start.
    base_len: usize,
}

impl RecordEncoder {
    /// `(v - offset) / scale` to the nearest integer (half away from zero), if it fits an i32.
    #[inline]
    fn to_int(v: f64, offset: f64) -> Option<i32> {
        let q = (v - offset) / LAS_SCALE_M;
        let n = q + 0.5f64.copysign(q); // the cast truncates towards zero
        (n > i32::MIN as f64 - 1.0 && n < i32::MAX as f64 + 1.0).then_some(n as i32)
    }

    /// Encodes `points` (with their sigmas when the layout has extra bytes) into `out`, one
    /// record each; returns the first point that does not fit the integer range.
    fn encode(
        &self,
        points: &[GeorefPoint],
        sigmas: Option<&[[f32; 2]]>,
        out: &mut [u8],
    ) -> Option<GeorefPoint> {
        let [ox, oy, oz] = self.offset_m;
        let source_id = self.source_id.to_le_bytes();
        let (record_len, base_len) = (self.record_len, self.base_len);
        for (k, (p, rec)) in points
            .iter()
            .zip(out.chunks_exact_mut(record_len))
            .enumerate()
        {
            if base_len + 8 <= record_len {
                let s = sigmas
                    .and_then(|s| s.get(k))
                    .copied()
                    .unwrap_or([f32::NAN; 2]);
                rec[base_len..base_len + 4].copy_from_slice(&s[0].to_le_bytes());
                rec[base_len + 4..base_len + 8].copy_from_slice(&s[1].to_le_bytes());
            }
            let (Some(x), Some(y), Some(z)) = (
                Self::to_int(p.easting_m, ox),
                Self::to_int(p.northing_m, oy),
                Self::to_int(p.h_m, oz),
            ) else {
                return Some(*p);
            };
            rec[0..4].copy_from_slice(&x.to_le_bytes());
            rec[4..8].copy_from_slice(&y.to_le_bytes());
            rec[8..12].copy_from_slice(&z.to_le_bytes());
            rec[12..14].copy_from_slice(&p.intensity.to_le_bytes());
            let flags =
                (u8::from(p.scan_direction_positive) << 6) | (u8::from(p.edge_of_flight_line) << 7);
            let gps_time = (p.time_s + self.to_adjusted_gps_time_s).to_le_bytes();
            match self.flavor {
                LasFlavor::Las14Format6 => {
                    rec[14] = (p.return_number & 0x0f) | ((p.number_of_returns & 0x0f) << 4);
                    rec[15] = flags; // classification flags 0, scanner channel 0
                    rec[16] = 0; // classification: created, never classified
                    rec[17] = 0; // user data
                    let units = p.scan_angle_deg as f64 / 0.006;
                    let angle = (units + 0.5f64.copysign(units)).clamp(-30_000.0, 30_000.0) as i16;
                    rec[18..20].copy_from_slice(&angle.to_le_bytes());
                    rec[20..22].copy_from_slice(&source_id);
                    rec[22..30].copy_from_slice(&gps_time);
                }
                LasFlavor::Las12Format1 => {
                    rec[14] =
                        (p.return_number & 0x07) | ((p.number_of_returns & 0x07) << 3) | flags;
                    rec[15] = 0; // classification
                    rec[16] = (p.scan_angle_deg.round().clamp(-90.0, 90.0) as i8) as u8;
                    rec[17] = 0; // user data
                    rec[18..20].copy_from_slice(&source_id);
                    rec[20..28].copy_from_slice(&gps_time);
                }
            }
        }
        None
    }
}

/// What a finished LAS file holds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LasSummary {
    pub points: u64,
    /// `[min, max]` of x, y, z (m) as the header has them, absent for an empty file.
    pub bounds_m: Option<[[f64; 3]; 2]>,
}

/// Streams georeferenced points of one strip into a LAS or LAZ file.
pub struct LasStripWriter {
    writer: Option<las::Writer<BackgroundFile>>,
    final_path: PathBuf,
    partial_path: PathBuf,
    options: LasOptions,
    format: las::point::Format,
    /// The reused slab of encoded records.
    slab: las::PointData,
    points_written: u64,
}

fn file_name(path: &Path) -> String {
    path.display().to_string()
}

/// A GeoTIFF GeoKeyDirectory naming a projected CRS by EPSG code, in metres.
fn geotiff_key_directory(epsg: u16) -> Vec<u8> {
    // header: KeyDirectoryVersion 1, KeyRevision 1.0, 4 keys
    let keys: [[u16; 4]; 5] = [
        [1, 1, 0, 4],
        [1024, 0, 1, 1],    // GTModelTypeGeoKey = ModelTypeProjected
        [1025, 0, 1, 1],    // GTRasterTypeGeoKey = RasterPixelIsArea
        [3072, 0, 1, epsg], // ProjectedCSTypeGeoKey
        [3076, 0, 1, 9001], // ProjLinearUnitsGeoKey = metre
    ];
    keys.iter()
        .flatten()
        .flat_map(|v| v.to_le_bytes())
        .collect()
}

impl LasStripWriter {
    /// Creates `<path>.partial` and writes the header; LAZ when `path` ends in `.laz`.
    pub fn create(path: &Path, options: LasOptions) -> Result<Self, LasError> {
        let compress = path
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| e.eq_ignore_ascii_case("laz"));
        let las_err = |source| LasError::Las {
            file: file_name(path),
            source,
        };
        let (version, format_number) = match options.flavor {
            LasFlavor::Las14Format6 => ((1, 4), 6),
            LasFlavor::Las12Format1 => ((1, 2), 1),
        };
        let mut format = las::point::Format::new(format_number).map_err(las_err)?;
        format.is_compressed = compress;
        let extra = options.tpu_extra_bytes && options.flavor == LasFlavor::Las14Format6;
        if extra {
            format.extra_bytes = TPU_EXTRA_BYTES;
        }
        let mut builder = Builder::from(version);
        builder.point_format = format;
        builder.system_identifier = "lidarmill".to_string();
        builder.generating_software = format!("lidarmill {}", env!("CARGO_PKG_VERSION"));
        builder.gps_time_type = las::GpsTimeType::Standard;
        builder.file_source_id = options.point_source_id;
        let transforms = Vector {
            x: Transform {
                scale: LAS_SCALE_M,
                offset: options.offset_m[0],
            },
            y: Transform {
                scale: LAS_SCALE_M,
                offset: options.offset_m[1],
            },
            z: Transform {
                scale: LAS_SCALE_M,
                offset: options.offset_m[2],
            },
        };
        builder.transforms = transforms;
        if options.flavor == LasFlavor::Las12Format1 {
            let epsg = options.crs_epsg.ok_or_else(|| LasError::NoEpsgCode {
                file: file_name(path),
                crs: options
                    .crs_wkt
                    .split('"')
                    .nth(1)
                    .unwrap_or("unnamed")
                    .to_string(),
            })?;
            builder.vlrs.push(Vlr {
                user_id: "LASF_Projection".to_string(),
                record_id: 34735,
                description: "GeoKeyDirectoryTag".to_string(),
                data: geotiff_key_directory(epsg),
            });
        }
        if extra {
            builder.vlrs.push(tpu_extra_bytes_vlr());
        }
        let mut header = builder.into_header().map_err(las_err)?;
        if options.flavor == LasFlavor::Las14Format6 {
            header
                .set_wkt_crs(options.crs_wkt.as_bytes().to_vec())
                .map_err(las_err)?;
        }
        let mut partial = path.as_os_str().to_owned();
        partial.push(".partial");
        let partial_path = PathBuf::from(partial);
        let file = File::create(&partial_path).map_err(|source| LasError::Io {
            file: file_name(&partial_path),
            source,
        })?;
        let writer = las::Writer::new(BackgroundFile::new(file), header).map_err(las_err)?;
        Ok(LasStripWriter {
            writer: Some(writer),
            final_path: path.to_path_buf(),
            partial_path,
            options,
            format,
            slab: PointDataBuilder::new()
                .with_format(format)
                .with_transforms(transforms)
                .build(),
            points_written: 0,
        })
    }

    /// Appends points (in acquisition order).
    pub fn write(&mut self, points: &[GeorefPoint]) -> Result<(), LasError> {
        self.write_with_sigmas(points, None)
    }

    /// Appends points with their TPU sigmas `[horizontal, vertical]` (m) when the writer was
    /// created with `tpu_extra_bytes`; `sigmas` must then have one entry per point (missing
    /// entries are written as NaN).
    pub fn write_with_sigmas(
        &mut self,
        points: &[GeorefPoint],
        sigmas: Option<&[[f32; 2]]>,
    ) -> Result<(), LasError> {
        let record_len = self.format.len() as usize;
        let encoder = RecordEncoder {
            flavor: self.options.flavor,
            offset_m: self.options.offset_m,
            source_id: self.options.point_source_id,
            to_adjusted_gps_time_s: self.options.to_adjusted_gps_time_s,
            record_len,
            base_len: record_len - self.format.extra_bytes as usize,
        };
        let slab = self.slab.resize_for(points.len());
        // encode in parallel, in blocks of records
        const BLOCK: usize = 32 * 1024;
        let bad = slab
            .par_chunks_mut(BLOCK * record_len)
            .enumerate()
            .map(|(i, out)| {
                let first = i * BLOCK;
                let n = out.len() / record_len;
                encoder.encode(
                    &points[first..first + n],
                    sigmas.map(|s| &s[first.min(s.len())..]),
                    out,
                )
            })
            .find_any(|r| r.is_some())
            .flatten();
        if let Some(p) = bad {
            return Err(LasError::OutOfRange {
                file: file_name(&self.final_path),
                easting_m: p.easting_m,
                northing_m: p.northing_m,
                h_m: p.h_m,
            });
        }
        if let Some(w) = self.writer.as_mut() {
            w.write_points(&self.slab).map_err(|source| LasError::Las {
                file: file_name(&self.final_path),
                source,
            })?;
        }
        self.points_written += points.len() as u64;
        Ok(())
    }

    /// Closes the file, writes the final header and renames it into place.
    pub fn finish(mut self) -> Result<LasSummary, LasError> {
        let mut bounds_m = None;
        if let Some(mut w) = self.writer.take() {
            let las_err = |source| LasError::Las {
                file: file_name(&self.final_path),
                source,
            };
            w.close().map_err(las_err)?;
            if self.points_written > 0 {
                let b = w.header().bounds();
                bounds_m = Some([[b.min.x, b.min.y, b.min.z], [b.max.x, b.max.y, b.max.z]]);
            }
            let file = w.into_inner().map_err(las_err)?;
            file.finish().map_err(|source| LasError::Io {
                file: file_name(&self.final_path),
                source,
            })?;
        }
        std::fs::rename(&self.partial_path, &self.final_path).map_err(|source| LasError::Io {
            file: file_name(&self.final_path),
            source,
        })?;
        Ok(LasSummary {
            points: self.points_written,
            bounds_m,
        })
    }
}

impl Drop for LasStripWriter {
    fn drop(&mut self) {
        // an unfinished writer leaves no partial file behind
        if self.writer.is_some() {
            self.writer = None;
            let _ = std::fs::remove_file(&self.partial_path);
        }
    }
}

/// A file written by a thread of its own: `write` hands blocks of 4 MiB to it, so that copying
/// them into the page cache (a third of a LAS writer's time on a small machine) overlaps with
/// encoding and the header statistics. `seek` and `flush` wait for the thread; an I/O error
/// comes back at the next of them, or at [`BackgroundFile::finish`].
pub(crate) struct BackgroundFile {
    tx: Option<SyncSender<IoMessage>>,
    thread: Option<JoinHandle<()>>,
    pending: Vec<u8>,
    /// Where the next byte goes, counting the pending ones.
    position: u64,
}

enum IoMessage {
    Data(Vec<u8>),
    Seek(u64, SyncSender<std::io::Result<u64>>),
    Flush(SyncSender<std::io::Result<()>>),
}

const BACKGROUND_BLOCK_BYTES: usize = 4 << 20;

impl BackgroundFile {
    pub(crate) fn new(mut file: File) -> Self {
        let (tx, rx) = sync_channel::<IoMessage>(2);
        let thread = std::thread::spawn(move || {
            let mut error: Option<std::io::Error> = None;
            for msg in rx {
                match msg {
                    IoMessage::Data(bytes) => {
                        if error.is_none()
                            && let Err(e) = file.write_all(&bytes)
                        {
                            error = Some(e);
                        }
                    }
                    IoMessage::Seek(to, reply) => {
                        let r = match error.take() {
                            Some(e) => Err(e),
                            None => file.seek(SeekFrom::Start(to)),
                        };
                        let _ = reply.send(r);
                    }
                    IoMessage::Flush(reply) => {
                        let r = match error.take() {
                            Some(e) => Err(e),
                            None => file.flush(),
                        };
                        let _ = reply.send(r);
                    }
                }
            }
        });
        BackgroundFile {
            tx: Some(tx),
            thread: Some(thread),
            pending: Vec::with_capacity(BACKGROUND_BLOCK_BYTES),
            position: 0,
        }
    }

    fn send(&mut self, msg: IoMessage) -> std::io::Result<()> {
        let gone = || std::io::Error::other("the file's writing thread stopped");
        self.tx
            .as_ref()
            .ok_or_else(gone)?
            .send(msg)
            .map_err(|_| gone())
    }

    fn send_pending(&mut self) -> std::io::Result<()> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let block = std::mem::replace(
            &mut self.pending,
            Vec::with_capacity(BACKGROUND_BLOCK_BYTES),
        );
        self.send(IoMessage::Data(block))
    }

    /// Writes what is pending, waits for the thread and returns the first error.
    pub(crate) fn finish(mut self) -> std::io::Result<()> {
        self.flush()?;
        self.tx = None;
        if let Some(t) = self.thread.take() {
            t.join()
                .map_err(|_| std::io::Error::other("the file's writing thread panicked"))?;
        }
        Ok(())
    }
}

impl Write for BackgroundFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.pending.extend_from_slice(buf);
        self.position += buf.len() as u64;
        if self.pending.len() >= BACKGROUND_BLOCK_BYTES {
            self.send_pending()?;
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.send_pending()?;
        let (reply_tx, reply_rx) = sync_channel(1);
        self.send(IoMessage::Flush(reply_tx))?;
        reply_rx
            .recv()
            .map_err(|_| std::io::Error::other("the file's writing thread stopped"))?
    }
}

impl Seek for BackgroundFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        let to = match pos {
            SeekFrom::Current(0) => return Ok(self.position),
            SeekFrom::Start(n) => n,
            SeekFrom::Current(d) => self
                .position
                .checked_add_signed(d)
                .ok_or_else(|| std::io::Error::other("seek before the start"))?,
            SeekFrom::End(_) => {
                return Err(std::io::Error::other("seek from the end is not supported"));
            }
        };
        self.send_pending()?;
        let (reply_tx, reply_rx) = sync_channel(1);
        self.send(IoMessage::Seek(to, reply_tx))?;
        self.position = reply_rx
            .recv()
            .map_err(|_| std::io::Error::other("the file's writing thread stopped"))??;
        Ok(self.position)
    }
}

impl Drop for BackgroundFile {
    fn drop(&mut self) {
        // an abandoned file: stop the thread without writing what is pending
        self.tx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coordinates_round_to_the_nearest_millimetre_half_away_from_zero() {
        assert_eq!(RecordEncoder::to_int(1000.0016, 1000.0), Some(2));
        assert_eq!(RecordEncoder::to_int(999.9984, 1000.0), Some(-2));
        assert_eq!(RecordEncoder::to_int(1000.0, 0.0), Some(1_000_000));
        assert_eq!(RecordEncoder::to_int(1000.0004, 1000.0), Some(0));
        assert_eq!(
            RecordEncoder::to_int(1000.0 + 2.2e6, 1000.0),
            None,
            "beyond the i32 range at 1 mm"
        );
        assert_eq!(RecordEncoder::to_int(f64::NAN, 0.0), None);
    }
}
