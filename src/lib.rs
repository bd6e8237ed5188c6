//! lidarmill: airborne LiDAR georeferencing, boresight calibration and accuracy reports.
//!
//! The numeric core is pure and synchronous (`linalg`, `geodesy`, `trajectory`, `georef`,
//! `calib`, `sim`): slices and values in, values out. `formats` reads and writes files; `pipeline` streams
//! strips from files through the core and is what the command line runs; `jobs` runs the same
//! pipelines as the service's job kinds; `blobs` holds bytes by key in a folder or an
//! S3-compatible bucket.

pub mod api;
pub mod blobs;
pub mod calib;
pub mod client;
pub mod faults;
pub mod formats;
pub mod geodesy;
pub mod georef;
pub mod jobs;
pub mod linalg;
pub mod pipeline;
pub mod report;
pub mod service;
pub mod sim;
pub mod store;
pub mod trajectory;
