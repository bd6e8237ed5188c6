//! The synthetic scene and exact ray casting.
//!
//! The scene lives in a local east-north-up Cartesian frame ([`crate::geodesy::LocalEnu`]) at a
//! geodetic origin: `x` east, `y` north, `z` up, metres. It is the union of
//!
//! - the **terrain**, the half-space below the plane `z = z0 + gx*x + gy*y` (`gx`, `gy` the
//!   slopes in m/m east and north, about 1 %), and
//! - **convex polyhedra**, each the intersection of half-spaces `n_i . p <= d_i` with outward
//!   unit normals `n_i`: gable-roof buildings, flat slabs (roads, parking lots, the pad of a
//!   calibrator) and square pyramids. Every solid reaches below the terrain, so there is no gap
//!   between an object and the ground.
//!
//! A ray `o + t*u` (unit `u`, `t >= 0` the distance in metres) is clipped against each
//! polyhedron by the Cyrus-Beck (slab) method: with `a_i = n_i . u` and `b_i = d_i - n_i . o`,
//! a face with `a_i < 0` is entered at `t = b_i / a_i` and one with `a_i > 0` left there; the ray
//! meets the solid on `[max t_enter, min t_exit]` when that interval is non-empty, at the face
//! that gives `max t_enter`, whose normal is the surface normal. A face parallel to the ray
//! (`a_i = 0`) rejects it when `b_i < 0`. A solid is skipped first when the ray misses its
//! bounding sphere or the sphere lies beyond the nearest hit so far. The terrain plane is hit at
//! `t = (d - n . o) / (n . u)` when `n . u < 0`. The hit is the nearest of all.
//!
//! [`Scene::implicit_m`] is the union's implicit function `min(f_terrain, min_k max_i(n_i . p -
//! d_i))`: negative inside the solid, zero on its surface, positive in the air. A point on the
//! scene's surface has `|implicit_m| ~ 0`, which is how the tests check hits and truth points.
//!
//! Object sizes are in [`SceneObject`]: heights are above the terrain at the object's centre
//! (gable roofs), or above the highest terrain under the footprint (flat slabs and pads, which
//! are horizontal and so stand a little proud of the sloping ground on its low side).

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// The terrain plane `z = z0_m + slope_east * x + slope_north * y` (ENU, metres).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TerrainSpec {
    /// Terrain height at the scene origin (m, ENU z).
    pub z0_m: f64,
    /// dz/dx, m per m eastward.
    pub slope_east: f64,
    /// dz/dy, m per m northward.
    pub slope_north: f64,
}

impl TerrainSpec {
    /// The terrain height (m, ENU z) at `(x_m, y_m)`.
    pub fn height_m(&self, x_m: f64, y_m: f64) -> f64 {
        self.z0_m + self.slope_east * x_m + self.slope_north * y_m
    }
}

/// One object of the scene, as a scenario gives it. Horizontal positions are ENU metres from
/// the scene origin; azimuths are clockwise from north, degrees.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum SceneObject {
    /// A building with a rectangular footprint, vertical walls and two roof planes meeting at a
    /// horizontal ridge along `azimuth_deg`.
    GableRoof {
        id: String,
        center_enu_m: [f64; 2],
        /// Direction of the ridge (and of the footprint's `length_m` side).
        azimuth_deg: f64,
        length_m: f64,
        width_m: f64,
        /// Eave height above the terrain at the centre.
        eave_height_m: f64,
        /// Ridge height above the terrain at the centre.
        ridge_height_m: f64,
    },
    /// A horizontal rectangular slab (road, parking lot) with vertical sides, its top
    /// `height_m` above the highest terrain under its footprint.
    FlatSurface {
        id: String,
        center_enu_m: [f64; 2],
        azimuth_deg: f64,
        length_m: f64,
        width_m: f64,
        height_m: f64,
    },
    /// A square pyramid calibrator standing on a square horizontal pad: pad top `pad_height_m`
    /// above the highest terrain under the pad, pyramid base `base_m` wide at the pad top, apex
    /// `height_m` above the pad top, base edges along `azimuth_deg`.
    Pyramid {
        id: String,
        center_enu_m: [f64; 2],
        azimuth_deg: f64,
        base_m: f64,
        height_m: f64,
        pad_m: f64,
        pad_height_m: f64,
    },
}

impl SceneObject {
    pub fn id(&self) -> &str {
        match self {
            SceneObject::GableRoof { id, .. }
            | SceneObject::FlatSurface { id, .. }
            | SceneObject::Pyramid { id, .. } => id,
        }
    }
    /// `gable_roof`, `flat_surface` or `pyramid` (the target kinds of FORMATS.md section 6).
    pub fn kind(&self) -> &'static str {
        match self {
            SceneObject::GableRoof { .. } => "gable_roof",
            SceneObject::FlatSurface { .. } => "flat_surface",
            SceneObject::Pyramid { .. } => "pyramid",
        }
    }
    pub fn center_enu_m(&self) -> [f64; 2] {
        match self {
            SceneObject::GableRoof { center_enu_m, .. }
            | SceneObject::FlatSurface { center_enu_m, .. }
            | SceneObject::Pyramid { center_enu_m, .. } => *center_enu_m,
        }
    }
    pub fn azimuth_deg(&self) -> f64 {
        match self {
            SceneObject::GableRoof { azimuth_deg, .. }
            | SceneObject::FlatSurface { azimuth_deg, .. }
            | SceneObject::Pyramid { azimuth_deg, .. } => *azimuth_deg,
        }
    }
    /// Footprint side lengths `(along azimuth, across)` in metres: for a pyramid, its pad.
    pub fn footprint_m(&self) -> (f64, f64) {
        match self {
            SceneObject::GableRoof {
                length_m, width_m, ..
            }
            | SceneObject::FlatSurface {
                length_m, width_m, ..
            } => (*length_m, *width_m),
            SceneObject::Pyramid { pad_m, .. } => (*pad_m, *pad_m),
        }
    }
    /// The footprint's corners (ENU metres, counter-clockwise seen from above), enlarged by
    /// `margin_m` on every side.
    pub fn footprint_corners_enu_m(&self, margin_m: f64) -> [[f64; 2]; 4] {
        let (length_m, width_m) = self.footprint_m();
        rectangle_corners(
            self.center_enu_m(),
            self.azimuth_deg(),
            length_m + 2.0 * margin_m,
            width_m + 2.0 * margin_m,
        )
    }
}

/// Unit vectors along an azimuth (clockwise from north) and 90 degrees to its right, in ENU.
fn azimuth_axes(azimuth_deg: f64) -> (Vector3<f64>, Vector3<f64>) {
    let (s, c) = azimuth_deg.to_radians().sin_cos();
    (Vector3::new(s, c, 0.0), Vector3::new(c, -s, 0.0))
}

/// Corners of a rectangle centred at `center`, `length_m` along the azimuth and `width_m`
/// across, counter-clockwise seen from above (east-north plane).
fn rectangle_corners(
    center: [f64; 2],
    azimuth_deg: f64,
    length_m: f64,
    width_m: f64,
) -> [[f64; 2]; 4] {
    let (along, right) = azimuth_axes(azimuth_deg);
    let (hl, hw) = (0.5 * length_m, 0.5 * width_m);
    let corner = |a: f64, r: f64| {
        [
            center[0] + a * along.x + r * right.x,
            center[1] + a * along.y + r * right.y,
        ]
    };
    // along x right is "down" in ENU, so (+a,+r) -> (+a,-r) -> (-a,-r) -> (-a,+r) turns left
    [
        corner(hl, hw),
        corner(hl, -hw),
        corner(-hl, -hw),
        corner(-hl, hw),
    ]
}

/// A bounding half-space `normal . p <= offset_m` with an outward unit normal.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HalfSpace {
    pub normal: Vector3<f64>,
    pub offset_m: f64,
}

impl HalfSpace {
    /// The half-space with outward normal along `normal` (normalized here) whose boundary plane
    /// passes through `point_m`.
    pub fn through(normal: Vector3<f64>, point_m: Vector3<f64>) -> HalfSpace {
        let n = normal.normalize();
        HalfSpace {
            normal: n,
            offset_m: n.dot(&point_m),
        }
    }
    /// Signed distance (m) of `p` from the boundary plane, positive outside.
    pub fn signed_distance_m(&self, p: Vector3<f64>) -> f64 {
        self.normal.dot(&p) - self.offset_m
    }
}

/// What a surface is made of, for the return intensity.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Material {
    Ground,
    Roof,
    Wall,
    Asphalt,
    Concrete,
    CalibratorPanel,
}

impl Material {
    /// Lambertian reflectance at the laser's wavelength (typical near-infrared values).
    pub fn reflectance(self) -> f64 {
        match self {
            Material::Ground => 0.30,
            Material::Roof => 0.40,
            Material::Wall => 0.35,
            Material::Asphalt => 0.12,
            Material::Concrete => 0.45,
            Material::CalibratorPanel => 0.80,
        }
    }
}

/// A convex polyhedron of the scene.
#[derive(Clone, Debug, PartialEq)]
pub struct Solid {
    /// Index of the [`SceneObject`] it belongs to (a pyramid has two solids: pad and pyramid).
    pub object: usize,
    pub faces: Vec<HalfSpace>,
    /// Material of each face (same order as `faces`).
    pub materials: Vec<Material>,
    pub bound_center_m: Vector3<f64>,
    pub bound_radius_m: f64,
}

impl Solid {
    fn new(object: usize, faces: Vec<(HalfSpace, Material)>, vertices: &[Vector3<f64>]) -> Solid {
        let n = vertices.len().max(1) as f64;
        let center = vertices.iter().fold(Vector3::zeros(), |acc, v| acc + *v) * (1.0 / n);
        let radius = vertices
            .iter()
            .map(|v| (*v - center).norm())
            .fold(0.0, f64::max);
        let (faces, materials) = faces.into_iter().unzip();
        // a millimetre of slack so that rounding never rejects a grazing ray
        Solid {
            object,
            faces,
            materials,
            bound_center_m: center,
            bound_radius_m: radius + 1e-3,
        }
    }

    /// The largest signed face distance: negative inside, zero on the surface.
    pub fn implicit_m(&self, p: Vector3<f64>) -> f64 {
        self.faces
            .iter()
            .map(|f| f.signed_distance_m(p))
            .fold(f64::NEG_INFINITY, f64::max)
    }

    /// Cyrus-Beck clipping: the entry distance and face of the ray `o + t u` (`u` unit), if the
    /// ray enters the solid at `t > 0`.
    pub fn entry(&self, o: Vector3<f64>, u: Vector3<f64>) -> Option<(f64, usize)> {
        let mut t_enter = f64::NEG_INFINITY;
        let mut t_exit = f64::INFINITY;
        let mut face = usize::MAX;
        for (i, f) in self.faces.iter().enumerate() {
            let a = f.normal.dot(&u);
            let b = f.offset_m - f.normal.dot(&o);
            if a == 0.0 {
                if b < 0.0 {
                    return None;
                }
                continue;
            }
            let t = b / a;
            if a < 0.0 {
                if t > t_enter {
                    t_enter = t;
                    face = i;
                }
            } else if t < t_exit {
                t_exit = t;
            }
            if t_enter > t_exit {
                return None;
            }
        }
        (t_enter > 0.0 && face != usize::MAX).then_some((t_enter, face))
    }
}

/// What a ray hit.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Surface {
    Terrain,
    /// Face `face` of solid `solid` (index into [`Scene::solids`]).
    Solid {
        solid: usize,
        face: usize,
    },
}

/// A ray's nearest intersection with the scene.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Distance from the ray origin (m).
    pub distance_m: f64,
    pub point_enu_m: Vector3<f64>,
    /// Outward unit normal of the surface hit (ENU).
    pub normal_enu: Vector3<f64>,
    pub surface: Surface,
    pub material: Material,
}

/// A problem with a scene object's numbers.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("objects[{index}] ({id}): {field} = {value}: {message}")]
pub struct SceneError {
    pub index: usize,
    pub id: String,
    pub field: &'static str,
    pub value: f64,
    pub message: &'static str,
}

/// The scene: terrain plane plus convex solids, ready for ray casting.
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    pub terrain: TerrainSpec,
    /// The terrain as a half-space (outward normal up).
    pub terrain_half_space: HalfSpace,
    pub objects: Vec<SceneObject>,
    pub solids: Vec<Solid>,
}

/// How far below the lowest terrain point of a footprint a solid reaches (m).
const FOUNDATION_DEPTH_M: f64 = 2.0;

impl Scene {
    /// Builds the solids of the objects; every size must be finite and positive, a ridge higher
    /// than the eaves.
    pub fn new(terrain: TerrainSpec, objects: &[SceneObject]) -> Result<Scene, SceneError> {
        let terrain_normal = Vector3::new(-terrain.slope_east, -terrain.slope_north, 1.0);
        let terrain_half_space =
            HalfSpace::through(terrain_normal, Vector3::new(0.0, 0.0, terrain.z0_m));
        let mut solids = Vec::new();
        for (index, object) in objects.iter().enumerate() {
            validate_object(index, object)?;
            build_solids(&terrain, index, object, &mut solids);
        }
        Ok(Scene {
            terrain,
            terrain_half_space,
            objects: objects.to_vec(),
            solids,
        })
    }

    /// The nearest hit of the ray from `origin_enu_m` along `direction_enu` (normalized here)
    /// within `max_range_m`, or `None`.
    pub fn cast(
        &self,
        origin_enu_m: Vector3<f64>,
        direction_enu: Vector3<f64>,
        max_range_m: f64,
    ) -> Option<Hit> {
        let u = direction_enu.normalize();
        let mut best: Option<(f64, Surface)> = None;
        let mut best_t = max_range_m;
        // terrain
        let ths = &self.terrain_half_space;
        let a = ths.normal.dot(&u);
        let b = ths.offset_m - ths.normal.dot(&origin_enu_m);
        if a < 0.0 && b < 0.0 {
            let t = b / a;
            if t <= best_t {
                best_t = t;
                best = Some((t, Surface::Terrain));
            }
        }
        for (k, solid) in self.solids.iter().enumerate() {
            // bounding sphere: closest approach of the ray to the centre
            let oc = solid.bound_center_m - origin_enu_m;
            let t_closest = oc.dot(&u);
            let r = solid.bound_radius_m;
            let d2 = oc.dot(&oc) - t_closest * t_closest;
            if d2 > r * r || t_closest + r < 0.0 || t_closest - r > best_t {
                continue;
            }
            if let Some((t, face)) = solid.entry(origin_enu_m, u)
                && t <= best_t
            {
                best_t = t;
                best = Some((t, Surface::Solid { solid: k, face }));
            }
        }
        let (t, surface) = best?;
        let (normal_enu, material) = match surface {
            Surface::Terrain => (ths.normal, Material::Ground),
            Surface::Solid { solid, face } => (
                self.solids[solid].faces[face].normal,
                self.solids[solid].materials[face],
            ),
        };
        Some(Hit {
            distance_m: t,
            point_enu_m: origin_enu_m + u * t,
            normal_enu,
            surface,
            material,
        })
    }

    /// The union's implicit function (m): negative inside, zero on the surface, positive in air.
    pub fn implicit_m(&self, p_enu_m: Vector3<f64>) -> f64 {
        self.solids
            .iter()
            .map(|s| s.implicit_m(p_enu_m))
            .fold(self.terrain_half_space.signed_distance_m(p_enu_m), f64::min)
    }

    /// The height (ENU z, m) of the scene's top surface at `(x_m, y_m)`: terrain or object.
    pub fn surface_height_m(&self, x_m: f64, y_m: f64) -> f64 {
        let top = self.max_object_top_m().max(self.terrain.height_m(x_m, y_m)) + 100.0;
        match self.cast(
            Vector3::new(x_m, y_m, top),
            Vector3::new(0.0, 0.0, -1.0),
            f64::INFINITY,
        ) {
            Some(hit) => hit.point_enu_m.z,
            None => self.terrain.height_m(x_m, y_m),
        }
    }

    fn max_object_top_m(&self) -> f64 {
        self.solids
            .iter()
            .map(|s| s.bound_center_m.z + s.bound_radius_m)
            .fold(f64::NEG_INFINITY, f64::max)
    }

    /// Distance (m) from `(x_m, y_m)` to the nearest object's footprint (0 inside one); infinite
    /// when there are no objects.
    pub fn clearance_m(&self, x_m: f64, y_m: f64) -> f64 {
        self.objects
            .iter()
            .map(|o| distance_to_footprint_m(o, x_m, y_m))
            .fold(f64::INFINITY, f64::min)
    }
}

fn distance_to_footprint_m(object: &SceneObject, x_m: f64, y_m: f64) -> f64 {
    let (along, right) = azimuth_axes(object.azimuth_deg());
    let c = object.center_enu_m();
    let d = Vector3::new(x_m - c[0], y_m - c[1], 0.0);
    let (length_m, width_m) = object.footprint_m();
    let da = (d.dot(&along).abs() - 0.5 * length_m).max(0.0);
    let dr = (d.dot(&right).abs() - 0.5 * width_m).max(0.0);
    da.hypot(dr)
}

fn validate_object(index: usize, object: &SceneObject) -> Result<(), SceneError> {
    let err = |field: &'static str, value: f64, message: &'static str| SceneError {
        index,
        id: object.id().to_string(),
        field,
        value,
        message,
    };
    let c = object.center_enu_m();
    for (field, v) in [
        ("center_enu_m[0]", c[0]),
        ("center_enu_m[1]", c[1]),
        ("azimuth_deg", object.azimuth_deg()),
    ] {
        if !v.is_finite() || v.abs() > 1e6 {
            return Err(err(
                field,
                v,
                "must be finite and within 1000 km of the origin",
            ));
        }
    }
    let positive: Vec<(&'static str, f64)> = match object {
        SceneObject::GableRoof {
            length_m,
            width_m,
            eave_height_m,
            ridge_height_m,
            ..
        } => {
            if ridge_height_m <= eave_height_m {
                return Err(err(
                    "ridge_height_m",
                    *ridge_height_m,
                    "must exceed eave_height_m",
                ));
            }
            vec![
                ("length_m", *length_m),
                ("width_m", *width_m),
                ("eave_height_m", *eave_height_m),
            ]
        }
        SceneObject::FlatSurface {
            length_m,
            width_m,
            height_m,
            ..
        } => {
            vec![
                ("length_m", *length_m),
                ("width_m", *width_m),
                ("height_m", *height_m),
            ]
        }
        SceneObject::Pyramid {
            base_m,
            height_m,
            pad_m,
            pad_height_m,
            ..
        } => {
            if pad_m < base_m {
                return Err(err(
                    "pad_m",
                    *pad_m,
                    "the pad must be at least as wide as the pyramid's base",
                ));
            }
            vec![
                ("base_m", *base_m),
                ("height_m", *height_m),
                ("pad_m", *pad_m),
                ("pad_height_m", *pad_height_m),
            ]
        }
    };
    for (field, v) in positive {
        if !(v.is_finite() && v > 0.0 && v < 1e5) {
            return Err(err(field, v, "must be positive and below 100 km"));
        }
    }
    Ok(())
}

/// Terrain heights at the corners of a footprint: (lowest, highest).
fn terrain_range_m(terrain: &TerrainSpec, corners: &[[f64; 2]; 4]) -> (f64, f64) {
    let hs = corners.map(|c| terrain.height_m(c[0], c[1]));
    (
        hs.iter().copied().fold(f64::INFINITY, f64::min),
        hs.iter().copied().fold(f64::NEG_INFINITY, f64::max),
    )
}

/// A box-like prism: four vertical sides of a rectangle, a bottom, and the given top faces.
fn rectangle_sides(
    center: Vector3<f64>,
    along: Vector3<f64>,
    right: Vector3<f64>,
    length_m: f64,
    width_m: f64,
    bottom_m: f64,
) -> Vec<HalfSpace> {
    let down = Vector3::new(0.0, 0.0, -1.0);
    vec![
        HalfSpace::through(along, center + along * (0.5 * length_m)),
        HalfSpace::through(-along, center - along * (0.5 * length_m)),
        HalfSpace::through(right, center + right * (0.5 * width_m)),
        HalfSpace::through(-right, center - right * (0.5 * width_m)),
        HalfSpace::through(down, Vector3::new(center.x, center.y, bottom_m)),
    ]
}

fn prism_vertices(corners: &[[f64; 2]; 4], bottom_m: f64, top_m: f64) -> Vec<Vector3<f64>> {
    corners
        .iter()
        .flat_map(|c| {
            [
                Vector3::new(c[0], c[1], bottom_m),
                Vector3::new(c[0], c[1], top_m),
            ]
        })
        .collect()
}

fn build_solids(
    terrain: &TerrainSpec,
    index: usize,
    object: &SceneObject,
    solids: &mut Vec<Solid>,
) {
    let (along, right) = azimuth_axes(object.azimuth_deg());
    let c2 = object.center_enu_m();
    let up = Vector3::new(0.0, 0.0, 1.0);
    match object {
        SceneObject::GableRoof {
            length_m,
            width_m,
            eave_height_m,
            ridge_height_m,
            ..
        } => {
            let corners = rectangle_corners(c2, object.azimuth_deg(), *length_m, *width_m);
            let (low_m, _) = terrain_range_m(terrain, &corners);
            let ground_m = terrain.height_m(c2[0], c2[1]);
            let bottom_m = low_m - FOUNDATION_DEPTH_M;
            let eave_m = ground_m + eave_height_m;
            let ridge_m = ground_m + ridge_height_m;
            let center = Vector3::new(c2[0], c2[1], ground_m);
            let ridge_point = Vector3::new(c2[0], c2[1], ridge_m);
            let rise_per_m = (ridge_m - eave_m) / (0.5 * width_m);
            // roof plane on the right side: z = ridge - rise * (right . (p - c)), outward normal
            // (rise*right + up) normalized; likewise on the left with -right
            let sides = rectangle_sides(center, along, right, *length_m, *width_m, bottom_m);
            let mut faces: Vec<(HalfSpace, Material)> =
                sides.into_iter().map(|h| (h, Material::Wall)).collect();
            faces[4].1 = Material::Ground;
            faces.push((
                HalfSpace::through(right * rise_per_m + up, ridge_point),
                Material::Roof,
            ));
            faces.push((
                HalfSpace::through(-right * rise_per_m + up, ridge_point),
                Material::Roof,
            ));
            let mut vertices = prism_vertices(&corners, bottom_m, eave_m);
            vertices.push(ridge_point + along * (0.5 * length_m));
            vertices.push(ridge_point - along * (0.5 * length_m));
            solids.push(Solid::new(index, faces, &vertices));
        }
        SceneObject::FlatSurface {
            length_m,
            width_m,
            height_m,
            ..
        } => {
            let corners = rectangle_corners(c2, object.azimuth_deg(), *length_m, *width_m);
            let (low_m, high_m) = terrain_range_m(terrain, &corners);
            let top_m = high_m + height_m;
            let bottom_m = low_m - FOUNDATION_DEPTH_M;
            let center = Vector3::new(c2[0], c2[1], top_m);
            let mut faces: Vec<(HalfSpace, Material)> =
                rectangle_sides(center, along, right, *length_m, *width_m, bottom_m)
                    .into_iter()
                    .map(|h| (h, Material::Concrete))
                    .collect();
            faces.push((HalfSpace::through(up, center), Material::Asphalt));
            solids.push(Solid::new(
                index,
                faces,
                &prism_vertices(&corners, bottom_m, top_m),
            ));
        }
        SceneObject::Pyramid {
            base_m,
            height_m,
            pad_m,
            pad_height_m,
            ..
        } => {
            let pad_corners = rectangle_corners(c2, object.azimuth_deg(), *pad_m, *pad_m);
            let (low_m, high_m) = terrain_range_m(terrain, &pad_corners);
            let pad_top_m = high_m + pad_height_m;
            let bottom_m = low_m - FOUNDATION_DEPTH_M;
            let pad_center = Vector3::new(c2[0], c2[1], pad_top_m);
            let mut pad_faces: Vec<(HalfSpace, Material)> =
                rectangle_sides(pad_center, along, right, *pad_m, *pad_m, bottom_m)
                    .into_iter()
                    .map(|h| (h, Material::Concrete))
                    .collect();
            pad_faces.push((HalfSpace::through(up, pad_center), Material::Concrete));
            solids.push(Solid::new(
                index,
                pad_faces,
                &prism_vertices(&pad_corners, bottom_m, pad_top_m),
            ));
            // the pyramid: four faces through the apex and a base edge, bottom at the pad top
            let apex = pad_center + up * *height_m;
            let half_base = 0.5 * base_m;
            let slope = height_m / half_base; // rise per metre towards the apex
            let mut faces = Vec::with_capacity(5);
            for dir in [along, -along, right, -right] {
                faces.push((
                    HalfSpace::through(dir * slope + up, apex),
                    Material::CalibratorPanel,
                ));
            }
            faces.push((
                HalfSpace::through(-up, pad_center),
                Material::CalibratorPanel,
            ));
            let base_corners = rectangle_corners(c2, object.azimuth_deg(), *base_m, *base_m);
            let mut vertices: Vec<Vector3<f64>> = base_corners
                .iter()
                .map(|c| Vector3::new(c[0], c[1], pad_top_m))
                .collect();
            vertices.push(apex);
            solids.push(Solid::new(index, faces, &vertices));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn terrain() -> TerrainSpec {
        TerrainSpec {
            z0_m: 10.0,
            slope_east: 0.008,
            slope_north: -0.006,
        }
    }

    fn house() -> SceneObject {
        SceneObject::GableRoof {
            id: "house".into(),
            center_enu_m: [100.0, 50.0],
            azimuth_deg: 30.0,
            length_m: 40.0,
            width_m: 20.0,
            eave_height_m: 6.0,
            ridge_height_m: 11.0,
        }
    }

    fn pyramid() -> SceneObject {
        SceneObject::Pyramid {
            id: "pyr".into(),
            center_enu_m: [-200.0, -100.0],
            azimuth_deg: 0.0,
            base_m: 20.0,
            height_m: 8.0,
            pad_m: 30.0,
            pad_height_m: 0.2,
        }
    }

    fn lot() -> SceneObject {
        SceneObject::FlatSurface {
            id: "lot".into(),
            center_enu_m: [0.0, 300.0],
            azimuth_deg: 90.0,
            length_m: 100.0,
            width_m: 60.0,
            height_m: 0.15,
        }
    }

    fn scene() -> Scene {
        Scene::new(terrain(), &[house(), pyramid(), lot()]).unwrap_or_else(|e| panic!("{e}"))
    }

    const DOWN: Vector3<f64> = Vector3::new(0.0, 0.0, -1.0);

    #[test]
    fn a_vertical_ray_hits_the_terrain_at_the_analytic_height() {
        let s = scene();
        let (x, y) = (-500.0, 400.0);
        let hit = s
            .cast(Vector3::new(x, y, 3000.0), DOWN, 1e4)
            .unwrap_or_else(|| panic!("no hit"));
        let z = 10.0 + 0.008 * x - 0.006 * y;
        assert!((hit.point_enu_m.z - z).abs() < 1e-9);
        assert!((hit.distance_m - (3000.0 - z)).abs() < 1e-9);
        assert_eq!(hit.surface, Surface::Terrain);
        let n = Vector3::new(-0.008, 0.006, 1.0).normalize();
        assert!((hit.normal_enu - n).norm() < 1e-15);
    }

    #[test]
    fn a_ray_hits_a_gable_roof_plane_at_the_analytic_point_and_gets_its_normal() {
        let s = scene();
        // 5 m to the right of the ridge (azimuth 30: right = (cos 30, -sin 30)), 7 m along it
        let (along, right) = azimuth_axes(30.0);
        let ground = terrain().height_m(100.0, 50.0);
        let p = Vector3::new(100.0, 50.0, 0.0) + right * 5.0 + along * 7.0;
        // roof: ridge 11 m, eaves 6 m at 10 m: z = ground + 11 - 0.5 * 5
        let z_roof = ground + 11.0 - 0.5 * 5.0;
        // a slanted ray aimed at that point
        let dir = Vector3::new(0.1, -0.2, -1.0).normalize();
        let origin = Vector3::new(p.x, p.y, z_roof) - dir * 2500.0;
        let hit = s.cast(origin, dir, 1e4).unwrap_or_else(|| panic!("no hit"));
        assert!(
            (hit.point_enu_m - Vector3::new(p.x, p.y, z_roof)).norm() < 1e-9,
            "{:?}",
            hit.point_enu_m
        );
        assert!((hit.distance_m - 2500.0).abs() < 1e-9);
        let n = (right * 0.5 + Vector3::new(0.0, 0.0, 1.0)).normalize();
        assert!((hit.normal_enu - n).norm() < 1e-12);
        assert_eq!(hit.material, Material::Roof);
        assert!(s.implicit_m(hit.point_enu_m).abs() < 1e-9);
    }

    #[test]
    fn a_ray_that_passes_beside_a_building_hits_the_ground() {
        let s = scene();
        let (_, right) = azimuth_axes(30.0);
        // 10.5 m from the ridge line: half a metre outside the wall
        let p = Vector3::new(100.0, 50.0, 0.0) + right * 10.5;
        let hit = s
            .cast(Vector3::new(p.x, p.y, 500.0), DOWN, 1e4)
            .unwrap_or_else(|| panic!("no hit"));
        assert_eq!(hit.surface, Surface::Terrain);
        assert!((hit.point_enu_m.z - terrain().height_m(p.x, p.y)).abs() < 1e-9);
        // and half a metre inside, the eave
        let q = Vector3::new(100.0, 50.0, 0.0) + right * 9.5;
        let hit = s
            .cast(Vector3::new(q.x, q.y, 500.0), DOWN, 1e4)
            .unwrap_or_else(|| panic!("no hit"));
        assert_eq!(hit.material, Material::Roof);
        assert!((hit.point_enu_m.z - (terrain().height_m(100.0, 50.0) + 6.0 + 0.25)).abs() < 1e-9);
    }

    #[test]
    fn a_horizontal_ray_into_a_wall_stops_at_the_wall() {
        let s = scene();
        let (along, right) = azimuth_axes(30.0);
        let ground = terrain().height_m(100.0, 50.0);
        // from 50 m to the right of the house, 3 m above ground, towards its centre line
        let origin = Vector3::new(100.0, 50.0, ground + 3.0) + right * 50.0 + along * 4.0;
        let hit = s
            .cast(origin, -right, 1e4)
            .unwrap_or_else(|| panic!("no hit"));
        assert_eq!(hit.material, Material::Wall);
        assert!((hit.distance_m - 40.0).abs() < 1e-9);
        assert!((hit.normal_enu - right).norm() < 1e-12);
    }

    #[test]
    fn a_vertical_ray_onto_the_pyramid_apex_returns_the_apex() {
        let s = scene();
        let pad_corners = rectangle_corners([-200.0, -100.0], 0.0, 30.0, 30.0);
        let (_, high) = terrain_range_m(&terrain(), &pad_corners);
        let apex_z = high + 0.2 + 8.0;
        let hit = s
            .cast(Vector3::new(-200.0, -100.0, 1000.0), DOWN, 1e4)
            .unwrap_or_else(|| panic!("no hit"));
        assert!((hit.point_enu_m.z - apex_z).abs() < 1e-9);
        assert_eq!(hit.material, Material::CalibratorPanel);
        // half-way down a face: 5 m east of the apex the face is 4 m lower
        let hit = s
            .cast(Vector3::new(-195.0, -100.0, 1000.0), DOWN, 1e4)
            .unwrap_or_else(|| panic!("no hit"));
        assert!((hit.point_enu_m.z - (apex_z - 4.0)).abs() < 1e-9);
        // on the pad, outside the base
        let hit = s
            .cast(Vector3::new(-188.0, -100.0, 1000.0), DOWN, 1e4)
            .unwrap_or_else(|| panic!("no hit"));
        assert!((hit.point_enu_m.z - (high + 0.2)).abs() < 1e-9);
    }

    #[test]
    fn a_flat_lot_is_horizontal_above_its_highest_ground() {
        let s = scene();
        let corners = rectangle_corners([0.0, 300.0], 90.0, 100.0, 60.0);
        let (_, high) = terrain_range_m(&terrain(), &corners);
        for (x, y) in [(-45.0, 280.0), (40.0, 320.0), (0.0, 300.0)] {
            let hit = s
                .cast(
                    Vector3::new(x, y, 900.0),
                    Vector3::new(0.01, 0.0, -1.0),
                    1e4,
                )
                .unwrap_or_else(|| panic!("no hit"));
            assert!((hit.point_enu_m.z - (high + 0.15)).abs() < 1e-9);
            assert_eq!(hit.material, Material::Asphalt);
        }
    }

    #[test]
    fn rays_pointing_up_or_beyond_range_miss() {
        let s = scene();
        assert!(
            s.cast(
                Vector3::new(0.0, 0.0, 100.0),
                Vector3::new(0.0, 0.3, 1.0),
                1e4
            )
            .is_none()
        );
        assert!(
            s.cast(Vector3::new(0.0, 0.0, 3000.0), DOWN, 1000.0)
                .is_none()
        );
    }

    #[test]
    fn bad_object_sizes_are_refused_with_the_field_named() {
        let bad = SceneObject::GableRoof {
            id: "b".into(),
            center_enu_m: [0.0, 0.0],
            azimuth_deg: 0.0,
            length_m: 10.0,
            width_m: f64::NAN,
            eave_height_m: 3.0,
            ridge_height_m: 5.0,
        };
        let err = Scene::new(terrain(), &[bad]).err().map(|e| e.field);
        assert_eq!(err, Some("width_m"));
    }

    #[test]
    fn footprint_corners_run_counter_clockwise() {
        let c = house().footprint_corners_enu_m(2.0);
        let area2: f64 = (0..4)
            .map(|i| c[i][0] * c[(i + 1) % 4][1] - c[(i + 1) % 4][0] * c[i][1])
            .sum();
        assert!(
            (0.5 * area2 - 44.0 * 24.0).abs() < 1e-6,
            "signed area {}",
            0.5 * area2
        );
    }
}
