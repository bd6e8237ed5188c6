//! Geoid undulation `N(lat, lon)` (m): the height of the geoid above the ellipsoid, so that
//! the ellipsoidal height is `h = H + N` with `H` the orthometric height (above the geoid,
//! "above sea level"). A [`Geoid`] is either a constant for a small site or a grid read from a
//! file in the NOAA/PROJ `.gtx` format, interpolated bilinearly.
//!
//! # What a constant costs
//!
//! The geoid is not level with the ellipsoid: its slope is the deflection of the vertical, and
//! one arcsecond of deflection is 0.48 cm of undulation per km. Over plains and low hills the
//! slope is typically 1 to 3 cm/km (deflections of 2 to 6 arcseconds); in mountains 10 to
//! 25 cm/km (20 to 50 arcseconds), more across ocean trenches and the steepest ranges. A
//! constant taken at a site's centre is wrong by the slope times the distance from the centre:
//! 2 cm/km over a 10 km block leaves +-10 cm at its edges, the size of airborne LiDAR's own
//! vertical error, while a 1 km site in flat country keeps it below 1.5 cm. To judge a site,
//! take `N` from a grid (EGM2008, or the national model) at two opposite corners: their
//! difference over the diagonal is the slope a constant ignores. A constant has no error at
//! all where it is a relative height that matters (strip to strip, or to check points that
//! are themselves ellipsoidal).
//!
//! # The `.gtx` format
//!
//! NOAA's vertical datum grid format, which PROJ reads (PROJ's `gtx` grids, e.g. `egm96_15.gtx`,
//! and the GEOID/VDatum grids); everything big-endian:
//!
//! | bytes | type | field |
//! |---|---|---|
//! | 0..8 | `f64` | latitude of the south-west (lower-left) node, degrees |
//! | 8..16 | `f64` | longitude of the south-west node, degrees, -180..180 or 0..360 |
//! | 16..24 | `f64` | latitude spacing, degrees |
//! | 24..32 | `f64` | longitude spacing, degrees |
//! | 32..36 | `i32` | rows |
//! | 36..40 | `i32` | columns |
//! | 40.. | `f32` x rows x columns | undulations (m), row by row from south to north, each row from west to east |
//!
//! The values are at the nodes (node `(i, j)` at latitude `lat0 + i dlat`, longitude
//! `lon0 + j dlon`). `-88.8888` marks a node without data; as PROJ does, so does any value
//! beyond +-1000 m. A point between nodes takes the bilinear interpolation of its four
//! neighbours, and is refused (with its latitude and longitude) if it is outside the grid or
//! any of them has no data. Longitudes are taken modulo 360 degrees from the grid's western
//! edge, so a grid in 0..360 serves -180..180 longitudes and the other way round; a grid that
//! goes round the whole earth (columns times spacing at least 360 degrees) wraps, its last
//! column interpolating towards the first.
//!
//! PROJ's GeoTIFF grids (`.tif`) are not read: `gdal_translate -of GTX grid.tif grid.gtx`
//! converts one, and a TIFF given here is refused with that advice.

use crate::formats::{FormatError, Place};
use std::fmt;
use std::fs::File;
use std::io::{self, Read};
use std::path::Path;

/// Errors of reading a geoid grid, parsing a geoid value, or interpolating.
#[derive(Debug, thiserror::Error)]
pub enum GeoidError {
    /// The grid file cannot be read, or its header or size is wrong (file and byte named).
    #[error(transparent)]
    Format(#[from] FormatError),
    /// A point outside the grid's extent.
    #[error("{file}: lat {lat_deg:.6} deg, lon {lon_deg:.6} deg is outside the grid ({extent})")]
    OutsideGrid {
        file: String,
        lat_deg: f64,
        lon_deg: f64,
        extent: String,
    },
    /// A point next to a grid node without data.
    #[error(
        "{file}: lat {lat_deg:.6} deg, lon {lon_deg:.6} deg: the grid has no data at the node at lat {} deg, lon {} deg (byte {offset_bytes})", short_deg(*node_lat_deg), short_deg(*node_lon_deg)
    )]
    NoData {
        file: String,
        lat_deg: f64,
        lon_deg: f64,
        node_lat_deg: f64,
        node_lon_deg: f64,
        offset_bytes: u64,
    },
    /// A command-line value that is neither a constant in metres nor a readable grid.
    #[error("geoid {value:?}: {message}")]
    Spec { value: String, message: String },
}

/// The geoid's undulation above the ellipsoid of the heights it is applied to.
#[derive(Clone, Debug, PartialEq)]
pub enum Geoid {
    /// One undulation (m) for every point: for a small site (see the module docs for what it
    /// costs).
    Constant(f64),
    /// A grid read from a file.
    Grid(GeoidGrid),
}

/// Largest constant undulation taken (m): the geoid lies within -107 and +86 m of the WGS84
/// ellipsoid everywhere, so a larger value is a mistake (a height, or feet).
const CONSTANT_LIMIT_M: f64 = 150.0;

impl Geoid {
    /// A geoid from a command-line value: a number with the unit `m` (`31.2m`, `-28.75 m`) is a
    /// constant undulation; anything else is the path of a `.gtx` grid, read now. A number
    /// without its unit, a constant beyond +-150 m, and an unreadable grid are errors.
    ///
    /// ```
    /// use lidarmill::geodesy::geoid::Geoid;
    /// assert_eq!(Geoid::parse_spec("31.2m").ok(), Some(Geoid::Constant(31.2)));
    /// assert!(Geoid::parse_spec("31.2").is_err());
    /// ```
    pub fn parse_spec(s: &str) -> Result<Geoid, GeoidError> {
        let t = s.trim();
        let spec_error = |message: String| GeoidError::Spec {
            value: s.to_string(),
            message,
        };
        if let Some(number) = t.strip_suffix('m')
            && let Ok(undulation_m) = number.trim_end().parse::<f64>()
        {
            if !undulation_m.is_finite() || undulation_m.abs() > CONSTANT_LIMIT_M {
                return Err(spec_error(format!(
                    "a constant undulation must be within +-{CONSTANT_LIMIT_M} m (the geoid lies within -107 and +86 m of the ellipsoid)"
                )));
            }
            return Ok(Geoid::Constant(undulation_m));
        }
        if t.parse::<f64>().is_ok() {
            return Err(spec_error(format!(
                "a constant undulation needs its unit, e.g. \"{t}m\""
            )));
        }
        if t.is_empty() {
            return Err(spec_error(
                "expected a constant undulation in metres (e.g. \"31.2m\") or the path of a .gtx grid"
                    .to_string(),
            ));
        }
        GeoidGrid::read_gtx(Path::new(t)).map(Geoid::Grid)
    }

    /// The undulation `N` (m) at geodetic latitude and longitude (radians): `h = H + N`.
    /// Errors: a point outside the grid or next to a node without data, named by its latitude
    /// and longitude.
    pub fn undulation_m(&self, lat_rad: f64, lon_rad: f64) -> Result<f64, GeoidError> {
        match self {
            Geoid::Constant(undulation_m) => Ok(*undulation_m),
            Geoid::Grid(grid) => grid.undulation_m(lat_rad, lon_rad),
        }
    }

    /// The ellipsoidal height (m) of a point at orthometric height `orthometric_h_m`:
    /// `h = H + N(lat, lon)`. Errors as [`Geoid::undulation_m`].
    pub fn orthometric_to_ellipsoidal_m(
        &self,
        orthometric_h_m: f64,
        lat_rad: f64,
        lon_rad: f64,
    ) -> Result<f64, GeoidError> {
        Ok(orthometric_h_m + self.undulation_m(lat_rad, lon_rad)?)
    }
}

/// A geoid grid: undulations (m) at the nodes of a regular latitude/longitude grid.
#[derive(Clone, PartialEq)]
pub struct GeoidGrid {
    /// The file's name as given, for messages.
    file: String,
    south_rad: f64,
    west_rad: f64,
    dlat_rad: f64,
    dlon_rad: f64,
    rows: usize,
    cols: usize,
    /// Columns in 360 degrees when the grid goes round the earth (it wraps), else `None`.
    wrap_cols: Option<usize>,
    /// Row by row from the south, each from the west.
    values_m: Vec<f32>,
}

impl fmt::Debug for GeoidGrid {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("GeoidGrid")
            .field("file", &self.file)
            .field("rows", &self.rows)
            .field("cols", &self.cols)
            .field("extent", &self.extent())
            .finish()
    }
}

/// Bytes of the `.gtx` header.
const GTX_HEADER_BYTES: usize = 40;
/// The `.gtx` no-data value.
const GTX_NO_DATA_M: f32 = -88.8888;
/// Values beyond this are no data too (PROJ's rule: some grids use other large values).
const NO_DATA_BEYOND_M: f32 = 1000.0;
/// Tolerance, in grid cells, for a point on the grid's edge.
const EDGE_CELLS: f64 = 1e-9;

impl GeoidGrid {
    /// Reads a `.gtx` grid file whole. Errors name the file and the byte: an unreadable file,
    /// a TIFF (not read; convert it to `.gtx`), a header field out of range, a file shorter or
    /// longer than its header says.
    pub fn read_gtx(path: &Path) -> Result<GeoidGrid, GeoidError> {
        let name = path.display().to_string();
        let io_error = |source: io::Error| FormatError::Io {
            file: name.clone(),
            source,
        };
        let file = File::open(path).map_err(io_error)?;
        let size_bytes = file.metadata().map_err(io_error)?.len();
        read_gtx_stream(
            &name,
            io::BufReader::with_capacity(1 << 20, file),
            Some(size_bytes),
        )
    }

    /// Reads a `.gtx` grid from a stream; `name` is the file's name for messages. Errors as
    /// [`GeoidGrid::read_gtx`].
    pub fn from_gtx_reader(name: &str, reader: impl Read) -> Result<GeoidGrid, GeoidError> {
        read_gtx_stream(name, reader, None)
    }

    /// The file's name as given.
    pub fn file(&self) -> &str {
        &self.file
    }

    /// Rows (south to north) and columns (west to east) of nodes.
    pub fn shape(&self) -> (usize, usize) {
        (self.rows, self.cols)
    }

    /// Whether longitudes wrap round the earth.
    pub fn wraps(&self) -> bool {
        self.wrap_cols.is_some()
    }

    /// The grid's extent, in degrees, for messages.
    fn extent(&self) -> String {
        let south = short_deg(self.south_rad.to_degrees());
        let north =
            short_deg((self.south_rad + self.dlat_rad * (self.rows - 1) as f64).to_degrees());
        let west = short_deg(self.west_rad.to_degrees());
        let east = short_deg((self.west_rad + self.dlon_rad * (self.cols - 1) as f64).to_degrees());
        if self.wraps() {
            format!("lat {south} to {north} deg, all longitudes")
        } else {
            format!("lat {south} to {north} deg, lon {west} to {east} deg")
        }
    }

    /// The undulation (m) at geodetic latitude and longitude (radians), by bilinear
    /// interpolation of the four nodes around the point. Errors: a point outside the grid, or
    /// next to a node without data, named by its latitude and longitude (degrees).
    pub fn undulation_m(&self, lat_rad: f64, lon_rad: f64) -> Result<f64, GeoidError> {
        let outside = || GeoidError::OutsideGrid {
            file: self.file.clone(),
            lat_deg: lat_rad.to_degrees(),
            lon_deg: lon_rad.to_degrees(),
            extent: self.extent(),
        };
        let row = (lat_rad - self.south_rad) / self.dlat_rad;
        let two_pi = std::f64::consts::TAU;
        let col = (lon_rad - self.west_rad).rem_euclid(two_pi) / self.dlon_rad;
        let last_row = (self.rows - 1) as f64;
        if !(row >= -EDGE_CELLS && row <= last_row + EDGE_CELLS && col.is_finite()) {
            return Err(outside());
        }
        // the cell: its south-west node (i0, j0) and the fractions across it
        let i0 = (row.floor().max(0.0) as usize).min(self.rows - 2);
        let fy = (row - i0 as f64).clamp(0.0, 1.0);
        let (j0, j1, fx) = match self.wrap_cols {
            Some(period) => {
                // col is in [0, period), up to rounding
                let j0 = (col.floor() as usize).min(period - 1);
                (j0, (j0 + 1) % period, (col - j0 as f64).clamp(0.0, 1.0))
            }
            None => {
                // a point just west of the western edge comes back as nearly 360 degrees east
                let col = if col > (self.cols - 1) as f64 + EDGE_CELLS
                    && (two_pi / self.dlon_rad - col) < EDGE_CELLS
                {
                    0.0
                } else {
                    col
                };
                if col > (self.cols - 1) as f64 + EDGE_CELLS {
                    return Err(outside());
                }
                let j0 = (col.floor() as usize).min(self.cols - 2);
                (j0, j0 + 1, (col - j0 as f64).clamp(0.0, 1.0))
            }
        };
        let node = |i: usize, j: usize| -> Result<f64, GeoidError> {
            let v = self.values_m[i * self.cols + j];
            if v == GTX_NO_DATA_M || v.abs() > NO_DATA_BEYOND_M || !v.is_finite() {
                return Err(GeoidError::NoData {
                    file: self.file.clone(),
                    lat_deg: lat_rad.to_degrees(),
                    lon_deg: lon_rad.to_degrees(),
                    node_lat_deg: (self.south_rad + i as f64 * self.dlat_rad).to_degrees(),
                    node_lon_deg: (self.west_rad + j as f64 * self.dlon_rad).to_degrees(),
                    offset_bytes: (GTX_HEADER_BYTES + 4 * (i * self.cols + j)) as u64,
                });
            }
            Ok(f64::from(v))
        };
        // a node of weight 0 (the point on a cell's edge) is not read, so a point on the edge
        // of the data is not refused for the no-data beyond it
        let mut undulation_m = 0.0;
        for (i, j, weight) in [
            (i0, j0, (1.0 - fx) * (1.0 - fy)),
            (i0, j1, fx * (1.0 - fy)),
            (i0 + 1, j0, (1.0 - fx) * fy),
            (i0 + 1, j1, fx * fy),
        ] {
            if weight > 0.0 {
                undulation_m += weight * node(i, j)?;
            }
        }
        Ok(undulation_m)
    }
}

/// The `.gtx` reader; `size_bytes`, when known, lets a short file be refused before its values
/// are read.
fn read_gtx_stream(
    name: &str,
    mut reader: impl Read,
    size_bytes: Option<u64>,
) -> Result<GeoidGrid, GeoidError> {
    let invalid = |place: Place, message: String| FormatError::Invalid {
        file: name.to_string(),
        place,
        message,
    };
    let io_error = |source: io::Error| FormatError::Io {
        file: name.to_string(),
        source,
    };
    let mut header = [0u8; GTX_HEADER_BYTES];
    let got = read_full(&mut reader, &mut header).map_err(io_error)?;
    if got >= 4 && (header[..4] == *b"II*\0" || header[..4] == *b"MM\0*") {
        return Err(invalid(
            Place::byte(0),
            "a TIFF (PROJ's GeoTIFF grid?): only .gtx grids are read; convert it with `gdal_translate -of GTX grid.tif grid.gtx`".to_string(),
        )
        .into());
    }
    if got < GTX_HEADER_BYTES {
        return Err(invalid(
            Place::byte(got as u64),
            format!("the file ends inside the {GTX_HEADER_BYTES}-byte .gtx header"),
        )
        .into());
    }
    let f64_at = |offset: usize| {
        let mut b = [0u8; 8];
        b.copy_from_slice(&header[offset..offset + 8]);
        f64::from_be_bytes(b)
    };
    let i32_at = |offset: usize| {
        let mut b = [0u8; 4];
        b.copy_from_slice(&header[offset..offset + 4]);
        i32::from_be_bytes(b)
    };
    let (south_deg, west_deg) = (f64_at(0), f64_at(8));
    let (dlat_deg, dlon_deg) = (f64_at(16), f64_at(24));
    let (rows, cols) = (i32_at(32), i32_at(36));
    let out_of_range = |offset: u64, field: &str, value: f64, allowed: &str| {
        GeoidError::from(FormatError::OutOfRange {
            file: name.to_string(),
            place: Place::byte_field(offset, field),
            value,
            allowed: allowed.to_string(),
        })
    };
    if !(-90.0..=90.0).contains(&south_deg) {
        return Err(out_of_range(0, "lat_deg", south_deg, "[-90, 90]"));
    }
    if !(-360.0..=360.0).contains(&west_deg) {
        return Err(out_of_range(8, "lon_deg", west_deg, "[-360, 360]"));
    }
    if !(dlat_deg > 0.0 && dlat_deg <= 180.0) {
        return Err(out_of_range(16, "dlat_deg", dlat_deg, "(0, 180]"));
    }
    if !(dlon_deg > 0.0 && dlon_deg <= 360.0) {
        return Err(out_of_range(24, "dlon_deg", dlon_deg, "(0, 360]"));
    }
    // a grid needs two nodes each way to interpolate; 2^24 is far beyond any real grid
    if !(2..=1 << 24).contains(&rows) {
        return Err(out_of_range(32, "rows", rows as f64, "[2, 16777216]"));
    }
    if !(2..=1 << 24).contains(&cols) {
        return Err(out_of_range(36, "cols", cols as f64, "[2, 16777216]"));
    }
    let (rows, cols) = (rows as usize, cols as usize);
    let north_deg = south_deg + dlat_deg * (rows - 1) as f64;
    if north_deg > 90.0 + 1e-9 {
        return Err(invalid(
            Place::byte_field(32, "rows"),
            format!(
                "{rows} rows of {dlat_deg} deg from lat {south_deg} deg reach lat {north_deg} deg, beyond the pole"
            ),
        )
        .into());
    }
    let nodes = rows as u64 * cols as u64;
    let needed_bytes = GTX_HEADER_BYTES as u64 + 4 * nodes;
    let truncated = |end_bytes: u64| {
        GeoidError::from(invalid(
            Place::byte(end_bytes),
            format!(
                "truncated: a grid of {rows} rows x {cols} columns needs {needed_bytes} bytes, the file ends at byte {end_bytes}"
            ),
        ))
    };
    if let Some(size_bytes) = size_bytes
        && size_bytes < needed_bytes
    {
        return Err(truncated(size_bytes));
    }
    // nodes fit in memory only up to what the platform can address
    let nodes_usize = usize::try_from(nodes).map_err(|_| {
        invalid(
            Place::byte_field(32, "rows"),
            format!("a grid of {rows} x {cols} nodes is too large for this machine"),
        )
    })?;
    // the vector grows with the data read, not with what the header claims
    let mut values_m = Vec::with_capacity(nodes_usize.min(1 << 22));
    let mut block = vec![0u8; 1 << 20];
    let mut offset_bytes = GTX_HEADER_BYTES as u64;
    while values_m.len() < nodes_usize {
        let want_bytes = ((nodes_usize - values_m.len()) * 4).min(block.len());
        let got = read_full(&mut reader, &mut block[..want_bytes]).map_err(io_error)?;
        values_m.extend(block[..got - got % 4].chunks_exact(4).map(|b| {
            let mut v = [0u8; 4];
            v.copy_from_slice(b);
            f32::from_be_bytes(v)
        }));
        offset_bytes += got as u64;
        if got < want_bytes {
            return Err(truncated(offset_bytes));
        }
    }
    let mut extra = [0u8; 1];
    if read_full(&mut reader, &mut extra).map_err(io_error)? > 0 {
        return Err(invalid(
            Place::byte(needed_bytes),
            format!(
                "the file goes on after the {needed_bytes} bytes a grid of {rows} rows x {cols} columns needs (not a .gtx grid, or a wrong header)"
            ),
        )
        .into());
    }
    // whole-earth grids wrap: columns in 360 degrees, when a whole number that the grid has
    let period = 360.0 / dlon_deg;
    let wrap_cols = ((period - period.round()).abs() < 1e-6 && cols as f64 >= period.round())
        .then_some(period.round() as usize);
    Ok(GeoidGrid {
        file: name.to_string(),
        south_rad: south_deg.to_radians(),
        west_rad: west_deg.to_radians(),
        dlat_rad: dlat_deg.to_radians(),
        dlon_rad: dlon_deg.to_radians(),
        rows,
        cols,
        wrap_cols,
        values_m,
    })
}

/// Degrees for messages: at most 9 decimals (0.1 mm), trailing zeros dropped, so that a value
/// that went through radians reads as the header wrote it.
fn short_deg(x_deg: f64) -> String {
    let s = format!("{x_deg:.9}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".to_string()
    } else {
        s.to_string()
    }
}

/// Reads until `buf` is full or the reader ends; returns the number of bytes read.
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut filled = 0;
    while filled < buf.len() {
        match r.read(&mut buf[filled..]) {
            Ok(0) => break,
            Ok(n) => filled += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(filled)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    /// A `.gtx` file's bytes: header, then `value(row, col)` for every node.
    fn gtx_bytes(
        south_deg: f64,
        west_deg: f64,
        dlat_deg: f64,
        dlon_deg: f64,
        rows: i32,
        cols: i32,
        value: impl Fn(i32, i32) -> f32,
    ) -> Vec<u8> {
        let mut b = Vec::new();
        for x in [south_deg, west_deg, dlat_deg, dlon_deg] {
            b.extend_from_slice(&x.to_be_bytes());
        }
        b.extend_from_slice(&rows.to_be_bytes());
        b.extend_from_slice(&cols.to_be_bytes());
        for i in 0..rows {
            for j in 0..cols {
                b.extend_from_slice(&value(i, j).to_be_bytes());
            }
        }
        b
    }

    fn write_temp(name: &str, bytes: &[u8]) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("lidarmill-geoid-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
        let path = dir.join(name);
        std::fs::write(&path, bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        path
    }

    fn grid(bytes: &[u8]) -> GeoidGrid {
        GeoidGrid::from_gtx_reader("test.gtx", bytes).unwrap_or_else(|e| panic!("{e}"))
    }

    fn at(g: &GeoidGrid, lat_deg: f64, lon_deg: f64) -> f64 {
        g.undulation_m(lat_deg.to_radians(), lon_deg.to_radians())
            .unwrap_or_else(|e| panic!("{e}"))
    }

    /// A regional grid: 30..32 deg N, 114..117 deg E, 0.5 deg steps, values 20 + row + 0.1 col^2.
    fn regional() -> Vec<u8> {
        gtx_bytes(30.0, 114.0, 0.5, 0.5, 5, 7, |i, j| {
            20.0 + i as f32 + 0.1 * (j * j) as f32
        })
    }

    #[test]
    fn a_gtx_grid_gives_its_node_values_at_the_nodes_and_bilinear_values_between() {
        let g = grid(&regional());
        assert_eq!(g.shape(), (5, 7));
        assert!(!g.wraps());
        for i in 0..5 {
            for j in 0..7 {
                let expected_m = 20.0 + i as f64 + 0.1 * (j * j) as f64;
                let n_m = at(&g, 30.0 + 0.5 * i as f64, 114.0 + 0.5 * j as f64);
                assert!((n_m - expected_m).abs() < 1e-5, "node {i} {j}: {n_m}");
            }
        }
        // the centre of the cell (1, 2)-(2, 3): the mean of its corners, 21.5 + 0.1 (4 + 9) / 2
        assert!((at(&g, 30.75, 115.25) - 22.15).abs() < 1e-5);
        // a point on the cell's western edge, a quarter of the way north: 21.25 + 0.4
        assert!((at(&g, 30.625, 115.0) - 21.65).abs() < 1e-5);
        // a quarter across and three quarters up the cell (0, 0): 20.75 + 0.1 * 0.25
        assert!((at(&g, 30.375, 114.125) - 20.775).abs() < 1e-5);
        // the north-east corner of the grid is inside it
        assert!((at(&g, 32.0, 117.0) - 27.6).abs() < 1e-5);
    }

    #[test]
    fn longitudes_are_taken_modulo_360_so_either_convention_reads_either_grid() {
        // the regional grid in 0..360 longitudes (a Western-hemisphere grid, as NOAA's are)
        let g = grid(&gtx_bytes(40.0, 250.0, 1.0, 1.0, 3, 4, |i, j| {
            (10 * i + j) as f32
        }));
        assert!((at(&g, 41.0, -108.5) - 11.5).abs() < 1e-6);
        assert!((at(&g, 41.0, 251.5) - 11.5).abs() < 1e-6);
        // the same grid in -180..180
        let h = grid(&gtx_bytes(40.0, -110.0, 1.0, 1.0, 3, 4, |i, j| {
            (10 * i + j) as f32
        }));
        assert!((at(&h, 41.0, 251.5) - 11.5).abs() < 1e-6);
        // a hair west of the western edge is on it
        assert!((at(&h, 41.0, -110.000_000_000_1) - 10.0).abs() < 1e-6);
    }

    #[test]
    fn a_whole_earth_grid_wraps_across_its_seam() {
        // 0..359 deg in 1 deg columns: the last column interpolates towards the first
        let value = |i: i32, j: i32| (10 * i) as f32 + 0.01 * (j % 360) as f32;
        let g = grid(&gtx_bytes(-90.0, 0.0, 45.0, 1.0, 5, 360, value));
        assert!(g.wraps());
        // between column 359 (23.59) and column 0 (20.0), at lat 0 (row 2)
        assert!((at(&g, 0.0, 359.5) - 21.795).abs() < 1e-5);
        assert!((at(&g, 0.0, -0.5) - 21.795).abs() < 1e-5);
        assert!((at(&g, 0.0, -180.0) - 21.8).abs() < 1e-5);
        // -180..180 with the seam column repeated (361 columns): both ends are the same place
        let h = grid(&gtx_bytes(-90.0, -180.0, 45.0, 1.0, 5, 361, value));
        assert!(h.wraps());
        assert!((at(&h, 0.0, 179.5) - 21.795).abs() < 1e-5);
        assert!((at(&h, 0.0, 180.0) - 20.0).abs() < 1e-5);
        assert!((at(&h, 0.0, -180.0) - 20.0).abs() < 1e-5);
        assert!((at(&h, 0.0, 540.0) - 20.0).abs() < 1e-5);
        // the poles are rows of the grid
        assert!((at(&h, 90.0, 10.0) - 41.9).abs() < 1e-5);
        // a grid short of 360 degrees does not wrap
        let k = grid(&gtx_bytes(-90.0, 0.0, 45.0, 1.0, 5, 359, value));
        assert!(!k.wraps());
        assert!(k.undulation_m(0.0, 359.5f64.to_radians()).is_err());
    }

    #[test]
    fn a_constant_geoid_is_the_same_everywhere_and_adds_to_orthometric_heights() {
        let g = Geoid::Constant(-28.75);
        assert_eq!(g.undulation_m(0.5, -2.0).ok(), Some(-28.75));
        assert_eq!(g.undulation_m(-1.2, 3.0).ok(), Some(-28.75));
        let h_m = g.orthometric_to_ellipsoidal_m(100.0, 0.5, -2.0).ok();
        assert_eq!(h_m, Some(71.25));
    }

    #[test]
    fn a_point_outside_the_grid_is_refused_with_its_latitude_and_longitude() {
        let g = grid(&regional());
        for (lat_deg, lon_deg) in [
            (29.9f64, 115.0f64),
            (32.1, 115.0),
            (31.0, 117.2),
            (31.0, 113.9),
        ] {
            let message = g
                .undulation_m(lat_deg.to_radians(), lon_deg.to_radians())
                .map_err(|e| e.to_string())
                .err()
                .unwrap_or_default();
            assert!(
                message.starts_with(&format!(
                    "test.gtx: lat {lat_deg:.6} deg, lon {lon_deg:.6} deg is outside the grid"
                )) && message.contains("lat 30 to 32 deg, lon 114 to 117 deg"),
                "{message}"
            );
        }
        let nan = g.undulation_m(f64::NAN, 2.0).map_err(|e| e.to_string());
        assert!(nan.is_err_and(|m| m.contains("outside the grid")));
    }

    #[test]
    fn a_point_next_to_a_node_without_data_is_refused_naming_the_node() {
        let g = grid(&gtx_bytes(30.0, 114.0, 0.5, 0.5, 5, 7, |i, j| {
            if (i, j) == (2, 3) {
                -88.8888
            } else if (i, j) == (4, 6) {
                3.0e4
            } else {
                20.0
            }
        }));
        let message = g
            .undulation_m(31.2f64.to_radians(), 115.3f64.to_radians())
            .map_err(|e| e.to_string())
            .err()
            .unwrap_or_default();
        // node (2, 3) is the 2 * 7 + 3 = 17th value, at byte 40 + 4 * 17
        assert_eq!(
            message,
            "test.gtx: lat 31.200000 deg, lon 115.300000 deg: the grid has no data at the node at lat 31 deg, lon 115.5 deg (byte 108)"
        );
        // a value beyond 1000 m is no data too
        let far = g.undulation_m(31.9f64.to_radians(), 116.9f64.to_radians());
        assert!(
            matches!(
                far,
                Err(GeoidError::NoData {
                    offset_bytes: 176,
                    ..
                })
            ),
            "{far:?}"
        );
        // a point on the edge of the data, whose no-data neighbour has weight 0, is served
        assert!((at(&g, 31.0, 115.0) - 20.0).abs() < 1e-6);
    }

    #[test]
    fn a_truncated_grid_is_refused_with_the_byte_where_it_ends() {
        let mut bytes = regional();
        bytes.truncate(40 + 4 * 20 + 2);
        // read from a stream: found when the values run out
        let e = GeoidGrid::from_gtx_reader("short.gtx", &bytes[..]).map_err(|e| e.to_string());
        assert_eq!(
            e.err().as_deref(),
            Some(
                "short.gtx: byte 122: truncated: a grid of 5 rows x 7 columns needs 180 bytes, the file ends at byte 122"
            )
        );
        // read from a file: found from its size, before the values are read
        let path = write_temp("short.gtx", &bytes);
        let e = GeoidGrid::read_gtx(&path).map_err(|e| e.to_string());
        let message = e.err().unwrap_or_default();
        assert!(
            message.starts_with(&path.display().to_string())
                && message.ends_with("byte 122: truncated: a grid of 5 rows x 7 columns needs 180 bytes, the file ends at byte 122"),
            "{message}"
        );
        let e = GeoidGrid::from_gtx_reader("tiny.gtx", &bytes[..30]).map_err(|e| e.to_string());
        assert_eq!(
            e.err().as_deref(),
            Some("tiny.gtx: byte 30: the file ends inside the 40-byte .gtx header")
        );
    }

    #[test]
    fn bad_headers_and_files_that_are_not_gtx_grids_are_refused_at_their_byte() {
        let cases: [(Vec<u8>, &str); 6] = [
            (
                gtx_bytes(30.0, 114.0, 0.0, 0.5, 5, 7, |_, _| 0.0),
                "g.gtx: byte 16, dlat_deg: 0 is outside (0, 180]",
            ),
            (
                gtx_bytes(95.0, 114.0, 0.5, 0.5, 5, 7, |_, _| 0.0),
                "g.gtx: byte 0, lat_deg: 95 is outside [-90, 90]",
            ),
            (
                gtx_bytes(30.0, f64::NAN, 0.5, 0.5, 5, 7, |_, _| 0.0),
                "g.gtx: byte 8, lon_deg: NaN is outside [-360, 360]",
            ),
            (
                gtx_bytes(30.0, 114.0, 0.5, 0.5, 5, 1, |_, _| 0.0),
                "g.gtx: byte 36, cols: 1 is outside [2, 16777216]",
            ),
            (
                gtx_bytes(80.0, 114.0, 5.0, 0.5, 5, 7, |_, _| 0.0),
                "g.gtx: byte 32, rows: 5 rows of 5 deg from lat 80 deg reach lat 100 deg, beyond the pole",
            ),
            (
                {
                    let mut b = regional();
                    b.extend_from_slice(&[0, 0, 0, 0]);
                    b
                },
                "g.gtx: byte 180: the file goes on after the 180 bytes a grid of 5 rows x 7 columns needs (not a .gtx grid, or a wrong header)",
            ),
        ];
        for (bytes, expected) in cases {
            let e = GeoidGrid::from_gtx_reader("g.gtx", &bytes[..]).map_err(|e| e.to_string());
            assert_eq!(e.err().as_deref(), Some(expected));
        }
        // a little-endian header (written by the wrong tool) has absurd rows, and the claimed
        // size is refused from the file's size without allocating it
        let mut le = regional();
        le[32..36].copy_from_slice(&5i32.to_le_bytes());
        le[36..40].copy_from_slice(&7i32.to_le_bytes());
        let e = GeoidGrid::from_gtx_reader("le.gtx", &le[..]).map_err(|e| e.to_string());
        assert_eq!(
            e.err().as_deref(),
            Some("le.gtx: byte 32, rows: 83886080 is outside [2, 16777216]")
        );
        let tiff = b"II*\0\x08\0\0\0 and the rest of a GeoTIFF grid";
        let e = GeoidGrid::from_gtx_reader("g.tif", &tiff[..]).map_err(|e| e.to_string());
        assert!(e.is_err_and(
            |m| m.starts_with("g.tif: byte 0: a TIFF") && m.contains("gdal_translate -of GTX")
        ));
    }

    #[test]
    fn a_cli_value_is_a_constant_with_its_unit_or_the_path_of_a_grid() {
        assert_eq!(Geoid::parse_spec("31.2m").ok(), Some(Geoid::Constant(31.2)));
        assert_eq!(
            Geoid::parse_spec(" -28.75 m ").ok(),
            Some(Geoid::Constant(-28.75))
        );
        let refused = |s: &str| Geoid::parse_spec(s).map_err(|e| e.to_string()).err();
        assert_eq!(
            refused("31.2").as_deref(),
            Some("geoid \"31.2\": a constant undulation needs its unit, e.g. \"31.2m\"")
        );
        assert!(refused("310m").is_some_and(|m| m.contains("within +-150 m")));
        assert!(refused("NaNm").is_some_and(|m| m.contains("within +-150 m")));
        assert!(refused("").is_some_and(|m| m.contains("or the path of a .gtx grid")));
        let path = write_temp("spec.gtx", &regional());
        let g = Geoid::parse_spec(&path.display().to_string()).unwrap_or_else(|e| panic!("{e}"));
        let n_m = g
            .undulation_m(31.0f64.to_radians(), 114.5f64.to_radians())
            .ok();
        assert!(n_m.is_some_and(|n| (n - 22.1).abs() < 1e-5), "{n_m:?}");
        let missing = path.with_file_name("missing.gtx");
        let message = refused(&missing.display().to_string()).unwrap_or_default();
        assert!(
            message.starts_with(&missing.display().to_string()),
            "{message}"
        );
    }
}
