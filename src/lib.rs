//! placerec: long-term visual place recognition.
//!
//! The math lives in [`features`], [`geometry`], [`solve`] and [`recognize`]; they know nothing of HTTP
//! or storage.
//! [`eval`] runs the papers' evaluation protocol on folder datasets. The service is built from
//! [`store`] (sled), [`jobs`] (background training) and [`api`] (axum).

pub mod api;
pub mod cli;
pub mod eval;
pub mod features;
pub mod geometry;
pub mod jobs;
pub mod recognize;
pub mod settings;
pub mod solve;
pub mod store;
