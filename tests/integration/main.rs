//! Integration tests, one binary (as ripgrep keeps them): the rendering model, the readers and
//! the command line.

mod cli;
mod formats;
mod model;
mod readers;
mod render;
mod store;
mod stream;
mod stress;
mod util;
