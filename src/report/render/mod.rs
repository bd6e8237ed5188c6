//! Rendering: PNG plots ([`plot`], drawn on a [`canvas::Canvas`], encoded by [`png`]) and the
//! self-contained HTML page ([`html`]), whose every number is a value of the [`Report`] that
//! `report.json` serialises.
//!
//! [`Report`]: crate::report::Report

pub mod canvas;
pub mod html;
pub mod plot;
pub mod png;
