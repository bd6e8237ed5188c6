//! `lidarmill simulate --las`: the simulated strips as a survey company would deliver them,
//! georeferenced LAS flight lines with vendor attributes, so that LAS input has data with a
//! known truth.
//!
//! The strips of a simulation folder `DIR` are georeferenced with the operator's calibration
//! (`DIR/sensor.json` as it is, in the CRS of `DIR/truth.json`'s `crs_epsg`) by
//! [`run_georef`] into the temporary folder `DIR/vendor_las.partial/` (removed at the end), and
//! each line is then rewritten, chunk by chunk, into two deliveries:
//!
//! | file | LAS | point format | GPS time (global encoding bit 0) | CRS |
//! |---|---|---|---|---|
//! | `DIR/las14/line_<n>.las` | 1.4 | 8 (RGB + NIR), or 7 (RGB) by [`Las14Format`]; 4 extra bytes | adjusted standard GPS time, `gps_s - 1e9` (set) | OGC WKT VLR (`LASF_Projection` 2112; bit 4 set), the text georef wrote |
//! | `DIR/las12/line_<n>.las` | 1.2 | 3 (RGB) | GPS seconds of the week (clear) | GeoTIFF keys, user-defined form (below) |
//!
//! `<n>` is the strip's number (`strip_<n>.lmr`); it is every point's `point_source_id` and the
//! header's file source id. Each file is written to `<name>.partial` and renamed when complete.
//!
//! # Kept from georef, per point
//!
//! X, Y, Z as the same integers with the same scale (0.001 m) and offsets, so the coordinates are
//! bit for bit georef's; the return number and count; intensity; the scan direction and edge of
//! flight line flags; the scan angle (LAS 1.4: the same 0.006 deg units; LAS 1.2: the nearest
//! whole degree of that angle, clamped to +-90); the GPS time (LAS 1.4: the same adjusted
//! standard time; LAS 1.2: `adjusted + 1e9 - week * 604800` s, exact in `f64`, with the week of
//! the strip's header). LAS 1.2 has 3 bits of return number and count: larger values become 7.
//!
//! # Vendor attributes, per point
//!
//! Deterministic, so a test can tell whether each survived a rewrite:
//!
//! - `pulse_index`: the record index (0-based) of the point's pulse in `strip_<n>.lmr`, which is
//!   also its record in `truth_<n>.bin`. Found by walking the strip's pulses alongside the line:
//!   the point's time back in the strip's time system (`adjusted - (week * 604800 - 1e9) -
//!   time_offset_s - shift`, `shift` the strip's time-system shift of georef) matches the next
//!   pulse with a return within [`PULSE_MATCH_TOLERANCE_S`]; pulses georef skipped are passed by.
//! - classification ([`classification_of`]): 7 (low point, noise) for every
//!   [`NOISE_EVERY_PULSES`]-th pulse index, else 2 (ground) below [`GROUND_BAND_M`] above the
//!   line's lowest point (the header's minimum Z), else 6 (building);
//! - user data: `pulse_index mod 256`;
//! - RGB ([`rgb_of`]): from the height fraction `f = (z - min z) / (max z - min z)` of the line
//!   (0 for a flat line): red `65535 f`, green `65535 - red`, blue `65535 (1 - |2 f - 1|)`,
//!   rounded;
//! - NIR (format 8, [`nir_of`]): `65535 - intensity`;
//! - LAS 1.4 extra bytes: one `u32` (data type 5) named `pulse_index`, described by an extra
//!   bytes VLR (`LASF_Spec` 4, one 192-byte descriptor, LAS 1.4 R15 table 24; options 0).
//!
//! # Vendor records (LAS 1.4)
//!
//! One VLR ([`vendor_vlr`]) and one EVLR ([`vendor_evlr`]) of the made-up user id
//! [`VENDOR_USER_ID`], record ids [`VENDOR_VLR_RECORD_ID`] and [`VENDOR_EVLR_RECORD_ID`], with
//! contents that depend only on the line number: a reader that rewrites a delivered line is
//! expected to carry them over byte for byte.
//!
//! # GeoTIFF keys (LAS 1.2)
//!
//! A GeoKeyDirectoryTag VLR (`LASF_Projection` 34735: `u16` header `1, 1, 0, 12`, then entries
//! `key, location, count, value`, sorted by key) and a GeoDoubleParamsTag VLR (34736, `f64`s),
//! in the user-defined form found in delivered files, for WGS 84 / UTM (EPSG 326zz north, 327zz
//! south):
//!
//! | key | name | value |
//! |---|---|---|
//! | 1024 | GTModelTypeGeoKey | 1 (projected) |
//! | 1025 | GTRasterTypeGeoKey | 1 (pixel is area) |
//! | 2048 | GeographicTypeGeoKey | 32767 (user-defined) |
//! | 2050 | GeogGeodeticDatumGeoKey | 32767 (user-defined) |
//! | 2054 | GeogAngularUnitsGeoKey | 9102 (degree) |
//! | 2056 | GeogEllipsoidGeoKey | 32767 (user-defined) |
//! | 2057 | GeogSemiMajorAxisGeoKey | double 0: 6378137 m |
//! | 2059 | GeogInvFlatteningGeoKey | double 1: 298.257223563 |
//! | 3072 | ProjectedCSTypeGeoKey | 32767 (user-defined) |
//! | 3074 | ProjectionGeoKey | 16000 + zone (north), 16100 + zone (south) |
//! | 3076 | ProjLinearUnitsGeoKey | 9001 (metre) |
//! | 4099 | VerticalUnitsGeoKey | 9001 (metre) |
//!
//! Another CRS is written as georef writes it: ProjectedCSTypeGeoKey = its EPSG code, metres,
//! no double parameters.
//!
//! Memory is a few chunks of [`REWRITE_CHUNK_POINTS`] points, whatever the line's size.

use super::georef::{
    DEFAULT_CHUNK_PULSES, GeorefRequest, OutputFormat, run_georef, to_seconds_of_week,
};
use super::{PipelineError, Progress};
use crate::formats::las::{ADJUSTED_GPS_OFFSET_S, GPS_WEEK_S, LasError, LasFlavor};
use crate::formats::lmr::{Pulse, PulseReader};
use crate::formats::sensor::SensorConfig;
use crate::geodesy::crs::{CrsSpec, EpsgCode};
use las::{Builder, GpsTimeType, PointData, PointDataBuilder, Vlr};
use serde::Serialize;
use serde_json::Value;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The made-up vendor's VLR user id.
pub const VENDOR_USER_ID: &str = "ACME_AIRBORNE";
/// Record id of the vendor's VLR.
pub const VENDOR_VLR_RECORD_ID: u16 = 1001;
/// Record id of the vendor's EVLR.
pub const VENDOR_EVLR_RECORD_ID: u16 = 1002;
/// Name of the `u32` extra bytes field.
pub const PULSE_INDEX_FIELD: &str = "pulse_index";
/// Points below this height above the line's lowest point are ground (class 2) (m).
pub const GROUND_BAND_M: f64 = 2.0;
/// Every this many pulse indices a point is low noise (class 7).
pub const NOISE_EVERY_PULSES: u32 = 97;
/// Points per rewritten chunk.
pub const REWRITE_CHUNK_POINTS: u64 = 256 * 1024;
/// Largest difference between a point's time and its pulse's (s).
pub const PULSE_MATCH_TOLERANCE_S: f64 = 1e-6;
/// Folder of georef's lines inside the simulation folder, removed at the end.
pub const TEMP_FOLDER: &str = "vendor_las.partial";

/// LAS 1.4 point format of the `las14` lines.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize)]
pub enum Las14Format {
    /// Point format 7: RGB.
    Rgb7,
    /// Point format 8: RGB and NIR (the default).
    #[default]
    RgbNir8,
}

impl Las14Format {
    fn number(self) -> u8 {
        match self {
            Las14Format::Rgb7 => 7,
            Las14Format::RgbNir8 => 8,
        }
    }
    /// Where the extra bytes start in the record.
    fn extra_at(self) -> usize {
        match self {
            Las14Format::Rgb7 => 36,
            Las14Format::RgbNir8 => 38,
        }
    }
}

/// How to write the vendor lines.
#[derive(Clone, Copy, Debug, Default)]
pub struct VendorLasOptions {
    pub las14_format: Las14Format,
}

/// One delivered line.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct VendorLine {
    /// The strip's number: file name, point source id and file source id.
    pub line: u16,
    pub las14_file: PathBuf,
    pub las12_file: PathBuf,
    pub points: u64,
}

/// What [`write_vendor_las`] wrote.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct VendorLasSummary {
    pub crs_epsg: u16,
    pub las14_format: u8,
    pub lines: Vec<VendorLine>,
    pub seconds: f64,
}

/// The vendor attributes of one point (module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct VendorAttributes {
    pub pulse_index: u32,
    pub classification: u8,
    pub user_data: u8,
    pub rgb: [u16; 3],
    pub nir: u16,
}

/// The classification of a point `h_above_lowest_m` above its line's lowest point: 7 (low
/// point) for every [`NOISE_EVERY_PULSES`]-th pulse index, else 2 (ground) below
/// [`GROUND_BAND_M`], else 6 (building).
///
/// ```
/// use lidarmill::pipeline::vendor_las::classification_of;
/// assert_eq!(classification_of(0.4, 5), 2);
/// assert_eq!(classification_of(6.0, 5), 6);
/// assert_eq!(classification_of(0.4, 97), 7);
/// ```
pub fn classification_of(h_above_lowest_m: f64, pulse_index: u32) -> u8 {
    if pulse_index.is_multiple_of(NOISE_EVERY_PULSES) {
        7
    } else if h_above_lowest_m < GROUND_BAND_M {
        2
    } else {
        6
    }
}

/// RGB of a point at `z_m` in a line whose heights span `[min_z_m, max_z_m]` (module docs).
///
/// ```
/// use lidarmill::pipeline::vendor_las::rgb_of;
/// assert_eq!(rgb_of(10.0, 10.0, 20.0), [0, 65535, 0]);
/// assert_eq!(rgb_of(15.0, 10.0, 20.0), [32768, 32767, 65535]);
/// assert_eq!(rgb_of(20.0, 10.0, 20.0), [65535, 0, 0]);
/// ```
pub fn rgb_of(z_m: f64, min_z_m: f64, max_z_m: f64) -> [u16; 3] {
    let span_m = max_z_m - min_z_m;
    let f = if span_m > 0.0 {
        ((z_m - min_z_m) / span_m).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let red = (f * 65535.0).round() as u16;
    let blue = ((1.0 - (2.0 * f - 1.0).abs()) * 65535.0).round() as u16;
    [red, 65535 - red, blue]
}

/// NIR of a point of `intensity`: `65535 - intensity`.
pub fn nir_of(intensity: u16) -> u16 {
    65535 - intensity
}

/// Every vendor attribute of a point (module docs).
pub fn vendor_attributes(
    pulse_index: u32,
    z_m: f64,
    intensity: u16,
    min_z_m: f64,
    max_z_m: f64,
) -> VendorAttributes {
    VendorAttributes {
        pulse_index,
        classification: classification_of(z_m - min_z_m, pulse_index),
        user_data: (pulse_index % 256) as u8,
        rgb: rgb_of(z_m, min_z_m, max_z_m),
        nir: nir_of(intensity),
    }
}

/// The vendor's VLR of line `line`: a JSON text naming the line.
pub fn vendor_vlr(line: u16) -> Vlr {
    Vlr {
        user_id: VENDOR_USER_ID.to_string(),
        record_id: VENDOR_VLR_RECORD_ID,
        description: "ACME line metadata".to_string(),
        data: format!(
            "{{\"vendor\":\"ACME Airborne\",\"project\":\"lidarmill simulation\",\"line\":{line},\"lift\":\"L{line:03}\"}}"
        )
        .into_bytes(),
    }
}

/// The vendor's EVLR of line `line`: a text head and 2048 bytes that depend on the line.
pub fn vendor_evlr(line: u16) -> Vlr {
    let mut data = format!("ACME LINE LOG v1\nline={line}\n").into_bytes();
    data.extend((0..2048u32).map(|i| ((i * 31 + u32::from(line) * 7) % 251) as u8));
    Vlr {
        user_id: VENDOR_USER_ID.to_string(),
        record_id: VENDOR_EVLR_RECORD_ID,
        description: "ACME line log".to_string(),
        data,
    }
}

/// The extra bytes VLR of the `u32` `pulse_index` field (LAS 1.4 R15 table 24).
pub fn pulse_index_extra_bytes_vlr() -> Vlr {
    let mut d = vec![0u8; 192];
    d[2] = 5; // data type: unsigned long (u32)
    d[3] = 0; // options: no no_data, min, max, scale or offset
    let name = PULSE_INDEX_FIELD.as_bytes();
    d[4..4 + name.len()].copy_from_slice(name);
    let description = b"pulse record in the raw strip";
    d[160..160 + description.len()].copy_from_slice(description);
    Vlr {
        user_id: "LASF_Spec".to_string(),
        record_id: 4,
        description: "Extra Bytes Record".to_string(),
        data: d,
    }
}

/// The GeoTIFF key VLRs of LAS 1.2 for `epsg` (module docs): the user-defined form for WGS 84 /
/// UTM, the EPSG code otherwise.
pub fn las12_geotiff_vlrs(epsg: u16) -> Vec<Vlr> {
    let projection = match epsg {
        32601..=32660 => Some(16000 + (epsg - 32600)),
        32701..=32760 => Some(16100 + (epsg - 32700)),
        _ => None,
    };
    let keys: Vec<[u16; 4]> = match projection {
        Some(projection) => vec![
            [1, 1, 0, 12],
            [1024, 0, 1, 1],
            [1025, 0, 1, 1],
            [2048, 0, 1, 32767],
            [2050, 0, 1, 32767],
            [2054, 0, 1, 9102],
            [2056, 0, 1, 32767],
            [2057, 34736, 1, 0],
            [2059, 34736, 1, 1],
            [3072, 0, 1, 32767],
            [3074, 0, 1, projection],
            [3076, 0, 1, 9001],
            [4099, 0, 1, 9001],
        ],
        None => vec![
            [1, 1, 0, 4],
            [1024, 0, 1, 1],
            [1025, 0, 1, 1],
            [3072, 0, 1, epsg],
            [3076, 0, 1, 9001],
        ],
    };
    let mut vlrs = vec![Vlr {
        user_id: "LASF_Projection".to_string(),
        record_id: 34735,
        description: "GeoKeyDirectoryTag".to_string(),
        data: keys
            .iter()
            .flatten()
            .flat_map(|v| v.to_le_bytes())
            .collect(),
    }];
    if projection.is_some() {
        vlrs.push(Vlr {
            user_id: "LASF_Projection".to_string(),
            record_id: 34736,
            description: "GeoDoubleParamsTag".to_string(),
            data: [6_378_137.0f64, 298.257_223_563]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
        });
    }
    vlrs
}

/// Georeferences the strips of the simulation folder `sim_dir` with its `sensor.json` and
/// writes every line as `sim_dir/las14/line_<n>.las` and `sim_dir/las12/line_<n>.las` (module
/// docs). `progress` sees georef's pulses, then the points rewritten.
///
/// Errors: a missing or malformed `truth.json`, `sensor.json`, trajectory or strip (the file and
/// the place), a file that cannot be written (its name), a point without its pulse in the
/// strip, or [`PipelineError::Cancelled`]. Partial files and the temporary folder are removed.
pub fn write_vendor_las(
    sim_dir: &Path,
    options: &VendorLasOptions,
    progress: &mut dyn Progress,
) -> Result<VendorLasSummary, PipelineError> {
    let started = Instant::now();
    let (crs_epsg, strips) = read_truth_index(&sim_dir.join("truth.json"))?;
    let sensor = SensorConfig::load(&sim_dir.join("sensor.json"))?;
    let temp = TempFolder::create(&sim_dir.join(TEMP_FOLDER))?;
    let las14_dir = sim_dir.join("las14");
    let las12_dir = sim_dir.join("las12");
    for dir in [&las14_dir, &las12_dir] {
        std::fs::create_dir_all(dir).map_err(io_error(dir))?;
    }
    let scans: Vec<PathBuf> = strips.iter().map(|(_, f)| sim_dir.join(f)).collect();
    let request = GeorefRequest {
        sensor: sensor.clone(),
        calibration: None,
        trajectory_path: sim_dir.join("trajectory.sbet"),
        corrected_trajectory_path: None,
        crs: CrsSpec::Epsg(EpsgCode(crs_epsg)),
        format: OutputFormat::Las,
        flavor: LasFlavor::Las14Format6,
        out_dir: temp.0.clone(),
        scans: scans.clone(),
        chunk_pulses: DEFAULT_CHUNK_PULSES,
        inputs: Default::default(),
    };
    progress.message("georeferencing");
    let report = run_georef(&request, progress)?;

    progress.message("writing vendor lines");
    progress.set_total(report.points_written.max(1));
    let mut done = 0u64;
    let mut lines = Vec::with_capacity(strips.len());
    for (((line, _), scan), strip) in strips.iter().zip(&scans).zip(&report.strips) {
        let las14_file = las14_dir.join(format!("line_{line}.las"));
        let las12_file = las12_dir.join(format!("line_{line}.las"));
        let points = rewrite_line(
            &LineFiles {
                georef: Path::new(&strip.output),
                strip: scan,
                las14: &las14_file,
                las12: &las12_file,
            },
            *line,
            crs_epsg,
            sensor.time_offset_s,
            options.las14_format,
            &mut |n| {
                done += n;
                progress.advance(done);
                progress.cancelled()
            },
        )?;
        lines.push(VendorLine {
            line: *line,
            las14_file,
            las12_file,
            points,
        });
    }
    temp.remove()?;
    Ok(VendorLasSummary {
        crs_epsg,
        las14_format: options.las14_format.number(),
        lines,
        seconds: started.elapsed().as_secs_f64(),
    })
}

fn io_error(path: &Path) -> impl Fn(std::io::Error) -> PipelineError + '_ {
    move |source| PipelineError::Io {
        file: path.display().to_string(),
        source,
    }
}

fn las_error(path: &Path) -> impl Fn(las::Error) -> PipelineError + '_ {
    move |source| {
        PipelineError::Las(LasError::Las {
            file: path.display().to_string(),
            source,
        })
    }
}

/// `crs_epsg` and the strips (`(number, lmr_file)`) of a simulation's `truth.json`.
fn read_truth_index(path: &Path) -> Result<(u16, Vec<(u16, String)>), PipelineError> {
    let file = path.display().to_string();
    let bad = |field: &str, message: &str| PipelineError::Input {
        file: file.clone(),
        message: format!("{field}: {message}"),
    };
    let text = std::fs::read_to_string(path).map_err(io_error(path))?;
    let v: Value = serde_json::from_str(&text).map_err(|e| PipelineError::Input {
        file: file.clone(),
        message: format!("line {}, column {}: {e}", e.line(), e.column()),
    })?;
    let crs_epsg = v
        .get("crs_epsg")
        .and_then(Value::as_u64)
        .and_then(|c| u16::try_from(c).ok())
        .ok_or_else(|| bad("crs_epsg", "missing or not an EPSG code"))?;
    let items = v
        .get("strips")
        .and_then(Value::as_array)
        .ok_or_else(|| bad("strips", "missing or not an array"))?;
    let mut strips = Vec::with_capacity(items.len());
    for (i, s) in items.iter().enumerate() {
        let number = s
            .get("strip")
            .and_then(Value::as_str)
            .and_then(|t| t.parse::<u16>().ok())
            .ok_or_else(|| {
                bad(
                    &format!("strips[{i}].strip"),
                    "missing or not a line number",
                )
            })?;
        let lmr = s
            .get("lmr_file")
            .and_then(Value::as_str)
            .ok_or_else(|| bad(&format!("strips[{i}].lmr_file"), "missing or not a string"))?;
        strips.push((number, lmr.to_string()));
    }
    if strips.is_empty() {
        return Err(bad("strips", "no strip"));
    }
    Ok((crs_epsg, strips))
}

/// A folder removed when dropped.
struct TempFolder(PathBuf);

impl TempFolder {
    /// Creates `path` empty (a folder left by an interrupted run is removed first).
    fn create(path: &Path) -> Result<TempFolder, PipelineError> {
        if path.exists() {
            std::fs::remove_dir_all(path).map_err(io_error(path))?;
        }
        std::fs::create_dir_all(path).map_err(io_error(path))?;
        Ok(TempFolder(path.to_path_buf()))
    }
    fn remove(self) -> Result<(), PipelineError> {
        let path = self.0.clone();
        std::mem::forget(self);
        std::fs::remove_dir_all(&path).map_err(io_error(&path))
    }
}

impl Drop for TempFolder {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A LAS file written to `<path>.partial` and renamed by `finish`; removed when dropped
/// unfinished.
struct PartialLas {
    writer: Option<las::Writer<BufWriter<File>>>,
    path: PathBuf,
    partial: PathBuf,
}

impl PartialLas {
    fn create(path: &Path, header: las::Header) -> Result<PartialLas, PipelineError> {
        let mut partial = path.as_os_str().to_owned();
        partial.push(".partial");
        let partial = PathBuf::from(partial);
        let file = File::create(&partial).map_err(io_error(path))?;
        let writer = las::Writer::new(BufWriter::with_capacity(1 << 20, file), header)
            .map_err(las_error(path))?;
        Ok(PartialLas {
            writer: Some(writer),
            path: path.to_path_buf(),
            partial,
        })
    }

    fn write(&mut self, points: &PointData) -> Result<(), PipelineError> {
        match self.writer.as_mut() {
            Some(w) => w.write_points(points).map_err(las_error(&self.path)),
            None => Ok(()),
        }
    }

    fn finish(mut self) -> Result<(), PipelineError> {
        if let Some(w) = self.writer.take() {
            let buffered = w.into_inner().map_err(las_error(&self.path))?;
            let file = buffered.into_inner().map_err(|e| PipelineError::Io {
                file: self.path.display().to_string(),
                source: e.into_error(),
            })?;
            file.sync_all().map_err(io_error(&self.path))?;
        }
        std::fs::rename(&self.partial, &self.path).map_err(io_error(&self.path))
    }
}

impl Drop for PartialLas {
    fn drop(&mut self) {
        if self.writer.take().is_some() {
            let _ = std::fs::remove_file(&self.partial);
        }
    }
}

/// The strip's pulses, walked once alongside its line.
struct PulseCursor<'a> {
    reader: PulseReader<'a>,
    name: String,
    buf: Vec<Pulse>,
    at: usize,
    /// Pulse index of `buf[0]`.
    first_index: u64,
}

impl PulseCursor<'_> {
    /// The index of the next pulse with a return at `time_s` (the strip's time system), passing
    /// the pulses before it.
    fn find(&mut self, time_s: f64) -> Result<u64, PipelineError> {
        loop {
            if self.at >= self.buf.len() {
                self.first_index += self.buf.len() as u64;
                self.at = 0;
                if self.reader.read_chunk(&mut self.buf, 1 << 16)? == 0 {
                    return Err(PipelineError::Input {
                        file: self.name.clone(),
                        message: format!(
                            "no pulse with a return at {time_s:.7} s after pulse {}",
                            self.first_index
                        ),
                    });
                }
            }
            let pulse = self.buf[self.at];
            let index = self.first_index + self.at as u64;
            self.at += 1;
            if !pulse.has_return() || pulse.time_s < time_s - PULSE_MATCH_TOLERANCE_S {
                continue;
            }
            if pulse.time_s <= time_s + PULSE_MATCH_TOLERANCE_S {
                return Ok(index);
            }
            return Err(PipelineError::Input {
                file: self.name.clone(),
                message: format!(
                    "pulse {index}: no pulse with a return at {time_s:.7} s (the next is at {:.7} s)",
                    pulse.time_s
                ),
            });
        }
    }
}

/// The files of one line.
struct LineFiles<'a> {
    georef: &'a Path,
    strip: &'a Path,
    las14: &'a Path,
    las12: &'a Path,
}

/// Bytes of a LAS point format 6 record, as georef writes it.
const FORMAT6_BYTES: usize = 30;

/// Rewrites georef's line into the two vendor files; `advance(points)` after each chunk returns
/// whether to stop. Returns the points written to each.
fn rewrite_line(
    files: &LineFiles,
    line: u16,
    crs_epsg: u16,
    time_offset_s: f64,
    format: Las14Format,
    advance: &mut dyn FnMut(u64) -> bool,
) -> Result<u64, PipelineError> {
    let mut reader = las::Reader::from_path(files.georef).map_err(las_error(files.georef))?;
    let source = reader.header().clone();
    let source_format = source.point_format();
    if source_format.to_u8().ok() != Some(6) || source_format.len() as usize != FORMAT6_BYTES {
        return Err(PipelineError::Input {
            file: files.georef.display().to_string(),
            message: "not a LAS point format 6 file without extra bytes".into(),
        });
    }
    let wkt = source
        .get_wkt_crs_bytes()
        .ok_or_else(|| PipelineError::Input {
            file: files.georef.display().to_string(),
            message: "no WKT CRS record".into(),
        })?
        .to_vec();
    let transforms = *source.transforms();
    let bounds = source.bounds();
    let (min_z_m, max_z_m) = (bounds.min.z, bounds.max.z);

    // times: the line's adjusted standard GPS time back to the strip's
    let pulses = PulseReader::open(files.strip)?;
    let info = super::georef::PulseReaderInfo {
        time_system: pulses.header().time_system,
        gps_week: pulses.header().gps_week,
    };
    let first_time_s = super::georef::strip_time_span(files.strip)?.0.map(|s| s[0]);
    let (shift_s, week) = to_seconds_of_week(info, first_time_s);
    let week = week.ok_or_else(|| PipelineError::Input {
        file: files.strip.display().to_string(),
        message: "no GPS week: the header has none and the strip no pulse".into(),
    })?;
    let week_start_adjusted_s = f64::from(week) * GPS_WEEK_S - ADJUSTED_GPS_OFFSET_S;
    let mut cursor = PulseCursor {
        reader: pulses,
        name: files.strip.display().to_string(),
        buf: Vec::new(),
        at: 0,
        first_index: 0,
    };

    let mut format14 = las::point::Format::new(format.number()).map_err(las_error(files.las14))?;
    format14.extra_bytes = 4;
    let mut b14 = Builder::from((1, 4));
    b14.point_format = format14;
    b14.transforms = transforms;
    b14.gps_time_type = GpsTimeType::Standard;
    b14.has_wkt_crs = true;
    b14.file_source_id = line;
    b14.system_identifier = "ACME ALS-9 S/N 0042".to_string();
    b14.generating_software = "ACME LineProc 4.2".to_string();
    b14.vlrs = vec![
        Vlr {
            user_id: "LASF_Projection".to_string(),
            record_id: 2112,
            description: "OGC WKT".to_string(),
            data: wkt,
        },
        pulse_index_extra_bytes_vlr(),
        vendor_vlr(line),
    ];
    b14.evlrs = vec![vendor_evlr(line)];
    let header14 = b14.into_header().map_err(las_error(files.las14))?;

    let format12 = las::point::Format::new(3).map_err(las_error(files.las12))?;
    let mut b12 = Builder::from((1, 2));
    b12.point_format = format12;
    b12.transforms = transforms;
    b12.gps_time_type = GpsTimeType::Week;
    b12.file_source_id = line;
    b12.system_identifier = "ACME ALS-9 S/N 0042".to_string();
    b12.generating_software = "ACME LineProc 4.2".to_string();
    b12.vlrs = las12_geotiff_vlrs(crs_epsg);
    let header12 = b12.into_header().map_err(las_error(files.las12))?;

    let mut out14 = PartialLas::create(files.las14, header14)?;
    let mut out12 = PartialLas::create(files.las12, header12)?;
    let mut input = PointDataBuilder::new().for_header(&source).build();
    let mut slab14 = PointDataBuilder::new()
        .with_format(format14)
        .with_transforms(transforms)
        .build();
    let mut slab12 = PointDataBuilder::new()
        .with_format(format12)
        .with_transforms(transforms)
        .build();
    let (len14, len12) = (format14.len() as usize, format12.len() as usize);
    let mut attributes: Vec<VendorAttributes> = Vec::new();
    let mut written = 0u64;
    loop {
        let n = reader
            .fill_points(REWRITE_CHUNK_POINTS, &mut input)
            .map_err(las_error(files.georef))?;
        if n == 0 {
            break;
        }
        attributes.clear();
        for rec in input.raw_bytes().chunks_exact(FORMAT6_BYTES) {
            let gps_time_s = f64_at(rec, 22);
            let time_s = gps_time_s - week_start_adjusted_s - time_offset_s - shift_s;
            let index = cursor.find(time_s)?;
            let pulse_index = u32::try_from(index).map_err(|_| PipelineError::Input {
                file: files.strip.display().to_string(),
                message: format!("pulse {index}: the index does not fit a u32"),
            })?;
            let z_m = transforms
                .z
                .direct(i32::from_le_bytes([rec[8], rec[9], rec[10], rec[11]]));
            let intensity = u16::from_le_bytes([rec[12], rec[13]]);
            attributes.push(vendor_attributes(
                pulse_index,
                z_m,
                intensity,
                min_z_m,
                max_z_m,
            ));
        }
        let count = attributes.len();
        let dst14 = slab14.resize_for(count);
        for ((src, dst), a) in input
            .raw_bytes()
            .chunks_exact(FORMAT6_BYTES)
            .zip(dst14.chunks_exact_mut(len14))
            .zip(&attributes)
        {
            encode_las14(src, dst, a, line, format);
        }
        let dst12 = slab12.resize_for(count);
        for ((src, dst), a) in input
            .raw_bytes()
            .chunks_exact(FORMAT6_BYTES)
            .zip(dst12.chunks_exact_mut(len12))
            .zip(&attributes)
        {
            encode_las12(src, dst, a, line, week_start_adjusted_s);
        }
        out14.write(&slab14)?;
        out12.write(&slab12)?;
        written += count as u64;
        if advance(count as u64) {
            return Err(PipelineError::Cancelled);
        }
    }
    out14.finish()?;
    out12.finish()?;
    Ok(written)
}

fn f64_at(rec: &[u8], at: usize) -> f64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&rec[at..at + 8]);
    f64::from_le_bytes(b)
}

/// A format 6 record `src` as a format 7 or 8 record with the vendor attributes and the extra
/// bytes (LAS 1.4 R15 tables 13-15).
fn encode_las14(src: &[u8], dst: &mut [u8], a: &VendorAttributes, line: u16, format: Las14Format) {
    dst[..FORMAT6_BYTES].copy_from_slice(&src[..FORMAT6_BYTES]);
    dst[16] = a.classification;
    dst[17] = a.user_data;
    dst[20..22].copy_from_slice(&line.to_le_bytes());
    for (k, c) in a.rgb.iter().enumerate() {
        dst[30 + 2 * k..32 + 2 * k].copy_from_slice(&c.to_le_bytes());
    }
    if format == Las14Format::RgbNir8 {
        dst[36..38].copy_from_slice(&a.nir.to_le_bytes());
    }
    let at = format.extra_at();
    dst[at..at + 4].copy_from_slice(&a.pulse_index.to_le_bytes());
}

/// The whole degrees nearest (half away from zero) to a LAS 1.4 scan angle of `units` x 0.006
/// deg, within +-90, computed in integers (millidegrees) so that it is exact.
fn scan_angle_rank_deg(units: i16) -> i8 {
    let millideg = i32::from(units) * 6;
    let rank = (millideg + 500 * millideg.signum()) / 1000;
    rank.clamp(-90, 90) as i8
}

/// A format 6 record `src` as a LAS 1.2 format 3 record (LAS 1.2 tables 4.4, 4.7) with the
/// vendor attributes and the GPS time in seconds of the week.
fn encode_las12(src: &[u8], dst: &mut [u8], a: &VendorAttributes, line: u16, week_start_s: f64) {
    dst[..14].copy_from_slice(&src[..14]); // X, Y, Z, intensity
    let return_number = (src[14] & 0x0f).min(7);
    let number_of_returns = (src[14] >> 4).min(7);
    // scan direction (bit 6) and edge of flight line (bit 7) sit where format 6 has them
    dst[14] = return_number | (number_of_returns << 3) | (src[15] & 0xc0);
    // synthetic, key-point, withheld: format 6's classification flag bits 0-2 to bits 5-7
    dst[15] = (a.classification & 0x1f) | ((src[15] & 0x07) << 5);
    dst[16] = scan_angle_rank_deg(i16::from_le_bytes([src[18], src[19]])) as u8;
    dst[17] = a.user_data;
    dst[18..20].copy_from_slice(&line.to_le_bytes());
    let seconds_of_week = f64_at(src, 22) - week_start_s;
    dst[20..28].copy_from_slice(&seconds_of_week.to_le_bytes());
    for (k, c) in a.rgb.iter().enumerate() {
        dst[28 + 2 * k..30 + 2 * k].copy_from_slice(&c.to_le_bytes());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::NoProgress;
    use crate::pipeline::simulate::{read_truth, simulate};
    use crate::sim::Scenario;
    use las::crs::GeoTiffData;

    fn temp_dir(name: &str) -> PathBuf {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        std::env::temp_dir().join(format!(
            "lidarmill-vendor-{name}-{}-{nanos}",
            std::process::id()
        ))
    }

    fn simulated(name: &str, scenario: &str) -> PathBuf {
        let dir = temp_dir(name);
        let scenario = Scenario::builtin(scenario).unwrap_or_else(|e| panic!("{e}"));
        simulate(&scenario, 7, &dir, &mut |_, _| {}).unwrap_or_else(|e| panic!("{e}"));
        dir
    }

    /// Every point of a LAS file, through the `las` crate's `Point`.
    fn points_of(path: &Path) -> (las::Header, Vec<las::Point>) {
        let mut reader = las::Reader::from_path(path).unwrap_or_else(|e| panic!("{e}"));
        let header = reader.header().clone();
        let data = reader.read_all().unwrap_or_else(|e| panic!("{e}"));
        let points = data
            .points()
            .map(|p| p.unwrap_or_else(|e| panic!("{e}")))
            .collect();
        (header, points)
    }

    fn raw_xyz(header: &las::Header, points: &[las::Point]) -> Vec<[i32; 3]> {
        let t = header.transforms();
        points
            .iter()
            .map(|p| {
                [
                    t.x.inverse(p.x).unwrap_or(i32::MIN),
                    t.y.inverse(p.y).unwrap_or(i32::MIN),
                    t.z.inverse(p.z).unwrap_or(i32::MIN),
                ]
            })
            .collect()
    }

    fn pulse_index(p: &las::Point) -> u32 {
        let b = &p.extra_bytes;
        assert_eq!(b.len(), 4);
        u32::from_le_bytes([b[0], b[1], b[2], b[3]])
    }

    #[test]
    fn the_lines_of_tiny_are_delivered_as_las_1_4_and_1_2_with_georefs_points_and_the_vendor_attributes()
     {
        let dir = simulated("tiny", "tiny");
        let summary = write_vendor_las(&dir, &VendorLasOptions::default(), &mut NoProgress)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(summary.crs_epsg, 32650);
        assert_eq!(summary.las14_format, 8);
        assert_eq!(
            summary.lines.iter().map(|l| l.line).collect::<Vec<_>>(),
            [1, 2]
        );
        assert!(!dir.join(TEMP_FOLDER).exists(), "temporary folder left");
        for sub in ["las14", "las12"] {
            let names: Vec<String> = std::fs::read_dir(dir.join(sub))
                .into_iter()
                .flatten()
                .flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect();
            let mut names = names;
            names.sort();
            assert_eq!(names, ["line_1.las", "line_2.las"], "{sub}");
        }

        // georef of the same strips with the same sensor.json, for the reference points
        let reference = dir.join("reference");
        let sensor = SensorConfig::load(&dir.join("sensor.json")).unwrap_or_else(|e| panic!("{e}"));
        let report = run_georef(
            &GeorefRequest {
                sensor,
                calibration: None,
                trajectory_path: dir.join("trajectory.sbet"),
                corrected_trajectory_path: None,
                crs: CrsSpec::Epsg(EpsgCode(32650)),
                format: OutputFormat::Las,
                flavor: LasFlavor::Las14Format6,
                out_dir: reference.clone(),
                scans: vec![dir.join("strip_1.lmr"), dir.join("strip_2.lmr")],
                chunk_pulses: 4096,
                inputs: Default::default(),
            },
            &mut NoProgress,
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let week_start_s = 2300.0 * GPS_WEEK_S - ADJUSTED_GPS_OFFSET_S;

        for (line, strip) in summary.lines.iter().zip(&report.strips) {
            let n = line.line;
            let (gh, georef) = points_of(Path::new(&strip.output));
            let (h14, p14) = points_of(&line.las14_file);
            let (h12, p12) = points_of(&line.las12_file);
            assert!(georef.len() > 10_000);
            assert_eq!((p14.len(), p12.len()), (georef.len(), georef.len()));
            assert_eq!(line.points, georef.len() as u64);

            // headers: versions, formats, time bases, CRS
            assert_eq!(h14.version(), las::Version::new(1, 4));
            assert_eq!(h14.point_format().to_u8().ok(), Some(8));
            assert_eq!(h14.point_format().extra_bytes, 4);
            assert_eq!(h14.gps_time_type(), GpsTimeType::Standard);
            assert!(h14.has_wkt_crs());
            assert_eq!(h14.get_wkt_crs_bytes(), gh.get_wkt_crs_bytes());
            assert!(
                h14.get_wkt_crs_bytes()
                    .is_some_and(|w| String::from_utf8_lossy(w).contains("UTM zone 50N"))
            );
            assert_eq!(h14.file_source_id(), n);
            assert_eq!(h12.version(), las::Version::new(1, 2));
            assert_eq!(h12.point_format().to_u8().ok(), Some(3));
            assert_eq!(h12.point_format().extra_bytes, 0);
            assert_eq!(h12.gps_time_type(), GpsTimeType::Week);
            assert!(!h12.has_wkt_crs() && h12.get_wkt_crs_bytes().is_none());
            assert_eq!(h12.file_source_id(), n);
            assert_eq!(h14.transforms(), gh.transforms());
            assert_eq!(h12.transforms(), gh.transforms());

            // the VLRs and the EVLR of LAS 1.4
            let vlr = |user: &str, id: u16| {
                h14.vlrs()
                    .iter()
                    .find(|v| v.user_id == user && v.record_id == id)
                    .map(|v| v.data.clone())
            };
            assert_eq!(
                vlr(VENDOR_USER_ID, VENDOR_VLR_RECORD_ID),
                Some(vendor_vlr(n).data)
            );
            assert!(
                String::from_utf8_lossy(&vendor_vlr(n).data).contains(&format!("\"line\":{n}"))
            );
            let extra = vlr("LASF_Spec", 4).unwrap_or_default();
            assert_eq!(extra.len(), 192);
            assert_eq!(extra[2], 5, "u32");
            assert_eq!(&extra[4..15], b"pulse_index");
            assert_eq!(extra[15], 0);
            assert_eq!(h14.evlrs().len(), 1);
            assert_eq!(h14.evlrs()[0].user_id, VENDOR_USER_ID);
            assert_eq!(h14.evlrs()[0].record_id, VENDOR_EVLR_RECORD_ID);
            assert_eq!(h14.evlrs()[0].data, vendor_evlr(n).data);
            assert_ne!(vendor_evlr(1).data, vendor_evlr(2).data);

            // the GeoTIFF keys of LAS 1.2
            let keys = h12
                .get_geotiff_crs()
                .unwrap_or_else(|e| panic!("{e}"))
                .map(|c| c.entries)
                .unwrap_or_default();
            let key = |id: u16| keys.iter().find(|k| k.id == id).map(|k| k.data.clone());
            let short = |id: u16| match key(id) {
                Some(GeoTiffData::U16(v)) => Some(v),
                _ => None,
            };
            let double = |id: u16| match key(id) {
                Some(GeoTiffData::Doubles(v)) => v.first().copied(),
                _ => None,
            };
            assert_eq!(short(1024), Some(1));
            assert_eq!(short(3072), Some(32767));
            assert_eq!(short(3074), Some(16050), "UTM zone 50 north");
            assert_eq!(short(2048), Some(32767));
            assert_eq!(short(3076), Some(9001));
            assert_eq!(double(2057), Some(6_378_137.0));
            assert_eq!(double(2059), Some(298.257_223_563));
            assert_eq!(
                keys.iter().map(|k| k.id).collect::<Vec<_>>(),
                [
                    1024, 1025, 2048, 2050, 2054, 2056, 2057, 2059, 3072, 3074, 3076, 4099
                ]
            );

            // points: XYZ bit for bit, the kept fields, the attributes
            let raw = raw_xyz(&gh, &georef);
            assert_eq!(raw_xyz(&h14, &p14), raw);
            assert_eq!(raw_xyz(&h12, &p12), raw);
            let (_, truth) =
                read_truth(&dir.join(format!("truth_{n}.bin"))).unwrap_or_else(|e| panic!("{e}"));
            let (min_z_m, max_z_m) = (h14.bounds().min.z, h14.bounds().max.z);
            assert_eq!((min_z_m, max_z_m), (gh.bounds().min.z, gh.bounds().max.z));
            let mut classes = [0usize; 256];
            let mut previous_index: Option<u32> = None;
            let mut worst_m: f64 = 0.0;
            for ((g, a), b) in georef.iter().zip(&p14).zip(&p12) {
                let index = pulse_index(a);
                assert!(previous_index.is_none_or(|p| index > p), "pulse order");
                previous_index = Some(index);
                // the pulse index names the pulse: its truth record has its time and its point
                let t = truth[index as usize];
                let gps_time_s = g.gps_time.unwrap_or(f64::NAN);
                assert!((t.time_s + week_start_s - gps_time_s).abs() < 1e-6);
                worst_m = worst_m.max(
                    ((a.x - t.easting_m).powi(2)
                        + (a.y - t.northing_m).powi(2)
                        + (a.z - t.h_m).powi(2))
                    .sqrt(),
                );
                let expected = vendor_attributes(index, a.z, g.intensity, min_z_m, max_z_m);
                for p in [a, b] {
                    assert_eq!(p.intensity, g.intensity);
                    assert_eq!(p.return_number, g.return_number);
                    assert_eq!(p.number_of_returns, g.number_of_returns);
                    assert_eq!(p.scan_direction, g.scan_direction);
                    assert_eq!(p.is_edge_of_flight_line, g.is_edge_of_flight_line);
                    assert_eq!(p.point_source_id, n);
                    assert_eq!(p.user_data, (index % 256) as u8);
                    assert_eq!(u8::from(p.classification), expected.classification);
                    let c = p.color.unwrap_or_default();
                    assert_eq!([c.red, c.green, c.blue], expected.rgb);
                }
                assert_eq!(a.gps_time, g.gps_time);
                assert_eq!(a.scan_angle, g.scan_angle);
                assert_eq!(a.nir, Some(65535 - g.intensity));
                assert_eq!(b.gps_time, Some(gps_time_s - week_start_s));
                assert!(b.gps_time.is_some_and(|s| (0.0..GPS_WEEK_S).contains(&s)));
                assert!((b.scan_angle - g.scan_angle).abs() <= 0.5 + 1e-3);
                assert_eq!(b.scan_angle.fract(), 0.0);
                classes[usize::from(expected.classification)] += 1;
                if expected.classification == 2 {
                    assert!(a.z - min_z_m < GROUND_BAND_M);
                }
            }
            // tiny's sensor.json is the truth, its ranges have 5 mm of noise
            assert!(worst_m < 0.05, "worst {worst_m} m");
            for class in [2, 6, 7] {
                assert!(classes[class] > 100, "class {class}: {}", classes[class]);
            }
            assert_eq!(classes.iter().sum::<usize>(), georef.len());
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn format_7_lines_carry_rgb_and_the_pulse_index_without_nir_and_pulse_indices_follow_a_time_offset()
     {
        // tiny-full has a time offset of 1.5 ms, which the pulse walk must undo
        let dir = simulated("tiny-full", "tiny-full");
        let options = VendorLasOptions {
            las14_format: Las14Format::Rgb7,
        };
        let summary =
            write_vendor_las(&dir, &options, &mut NoProgress).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(summary.las14_format, 7);
        let line = &summary.lines[1];
        let (h14, p14) = points_of(&line.las14_file);
        assert_eq!(h14.point_format().to_u8().ok(), Some(7));
        assert_eq!(h14.point_format().len(), 36 + 4);
        let (_, truth) = read_truth(&dir.join("truth_2.bin")).unwrap_or_else(|e| panic!("{e}"));
        let week_start_s = 2300.0 * GPS_WEEK_S - ADJUSTED_GPS_OFFSET_S;
        assert!(p14.len() > 10_000);
        for p in &p14 {
            assert!(p.nir.is_none() && p.color.is_some());
            let t = truth[pulse_index(p) as usize];
            let gps_time_s = p.gps_time.unwrap_or(f64::NAN);
            assert!((t.time_s + 0.0015 + week_start_s - gps_time_s).abs() < 1e-6);
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_folder_without_truth_json_is_refused_naming_it_and_writes_nothing() {
        let dir = temp_dir("empty");
        std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{e}"));
        let e = write_vendor_las(&dir, &VendorLasOptions::default(), &mut NoProgress)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            e.starts_with(&dir.join("truth.json").display().to_string()),
            "{e}"
        );
        std::fs::write(
            dir.join("truth.json"),
            r#"{"crs_epsg": 32650, "strips": [{"strip": "A"}]}"#,
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let e = write_vendor_las(&dir, &VendorLasOptions::default(), &mut NoProgress)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            e.ends_with("truth.json: strips[0].strip: missing or not a line number"),
            "{e}"
        );
        assert!(!dir.join("las14").exists() && !dir.join(TEMP_FOLDER).exists());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_point_whose_pulse_is_not_in_the_strip_is_an_error_naming_the_strip() {
        let dir = temp_dir("cursor");
        std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{e}"));
        let path = dir.join("s.lmr");
        let header = crate::formats::lmr::LmrHeader {
            time_system: crate::formats::lmr::TimeSystem::GpsSow,
            gps_week: Some(2300),
            strip: "1".into(),
            sensor: None,
            extra: Default::default(),
        };
        let pulse = |time_s: f64, flags: u32| Pulse {
            time_s,
            range_m: 100.0,
            scan_angle_rad: 0.0,
            along_angle_rad: 0.0,
            intensity: 1,
            return_number: 1,
            number_of_returns: 1,
            flags,
        };
        let mut w = crate::formats::lmr::LmrWriter::create(&path, &header)
            .unwrap_or_else(|e| panic!("{e}"));
        w.write(&[
            pulse(10.0, 0),
            pulse(10.001, 1),
            pulse(10.002, 0),
            pulse(10.003, 0),
        ])
        .unwrap_or_else(|e| panic!("{e}"));
        w.finish().unwrap_or_else(|e| panic!("{e}"));
        let mut cursor = PulseCursor {
            reader: PulseReader::open(&path).unwrap_or_else(|e| panic!("{e}")),
            name: path.display().to_string(),
            buf: Vec::new(),
            at: 0,
            first_index: 0,
        };
        // pulse 1 has no return and is passed by; the match allows rounding of the time
        assert_eq!(cursor.find(10.0).ok(), Some(0));
        assert_eq!(cursor.find(10.002 + 3e-7).ok(), Some(2));
        let e = cursor
            .find(10.0025)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert_eq!(
            e,
            format!(
                "{}: pulse 3: no pulse with a return at 10.0025000 s (the next is at 10.0030000 s)",
                path.display()
            )
        );
        let e = cursor
            .find(10.004)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            e.contains("no pulse with a return at 10.0040000 s after pulse 4"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_attribute_rules_give_the_documented_values() {
        assert_eq!(classification_of(1.99, 1), 2);
        assert_eq!(classification_of(2.0, 1), 6);
        assert_eq!(classification_of(30.0, 0), 7);
        assert_eq!(classification_of(0.0, 194), 7);
        assert_eq!(rgb_of(5.0, 5.0, 5.0), [0, 65535, 0], "a flat line");
        assert_eq!(rgb_of(12.5, 10.0, 20.0), [16384, 49151, 32768]);
        assert_eq!(rgb_of(25.0, 10.0, 20.0), [65535, 0, 0], "clamped");
        assert_eq!(nir_of(1000), 64535);
        let a = vendor_attributes(300, 11.0, 77, 10.0, 20.0);
        assert_eq!(
            a,
            VendorAttributes {
                pulse_index: 300,
                classification: 2,
                user_data: 44,
                rgb: [6554, 58981, 13107],
                nir: 65458,
            }
        );
    }

    #[test]
    fn scan_angles_become_the_nearest_whole_degree_half_away_from_zero() {
        // 250 units are 1.5 deg exactly
        let ranks: Vec<i8> = [0, 83, 84, 249, 250, -250, -251, 15_000, 30_000, -30_000]
            .into_iter()
            .map(scan_angle_rank_deg)
            .collect();
        assert_eq!(ranks, [0, 0, 1, 1, 2, -2, -2, 90, 90, -90]);
    }

    #[test]
    fn a_non_utm_crs_is_keyed_by_its_epsg_code_in_las_1_2() {
        let vlrs = las12_geotiff_vlrs(4547);
        assert_eq!(vlrs.len(), 1);
        let words: Vec<u16> = vlrs[0]
            .data
            .chunks_exact(2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]))
            .collect();
        assert_eq!(
            words,
            [
                1, 1, 0, 4, 1024, 0, 1, 1, 1025, 0, 1, 1, 3072, 0, 1, 4547, 3076, 0, 1, 9001
            ]
        );
        // south zones are 16100 + zone
        let south = las12_geotiff_vlrs(32733);
        let words: Vec<u16> = south[0]
            .data
            .chunks_exact(2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]))
            .collect();
        assert!(words.chunks_exact(4).any(|k| k == [3074, 0, 1, 16133]));
    }
}
