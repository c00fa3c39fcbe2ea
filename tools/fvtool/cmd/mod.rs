//! One module per subcommand (two for close pairs).

pub mod balance;
pub mod bench;
pub mod compare;
pub mod info;
pub mod pack;
pub mod render;
pub mod volume;
