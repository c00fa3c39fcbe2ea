//! `fvtool`: the command line. Thin glue: each subcommand (`cmd/`) parses and validates its flags
//! into plain objects (`cli/`), shows progress and prints results; the library does the work.

#![allow(rustdoc::broken_intra_doc_links, reason = "flag docs are clap's help text, where brackets mean optional parts")]

mod cli;
mod cluster;
mod cmd;

use clap::Parser;
use cli::{Cli, Command};

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo(a) => cmd::render::demo(a.output),
        Command::Render(a) => cmd::render::render_cmd(*a),
        Command::Compare(a) => cmd::compare::compare_cmd(a),
        Command::Composite(a) => cmd::compare::composite_cmd(a),
        Command::Balance(a) => cmd::balance::balance_cmd(a),
        Command::Bench(a) => cmd::bench::bench_cmd(a),
        Command::Pack(a) => cmd::pack::pack_cmd(*a),
        Command::Info(a) => cmd::info::info_cmd(a),
        Command::Verify(a) => cmd::info::verify_cmd(a),
        Command::Synth(a) => cmd::volume::synth_cmd(a),
        Command::Convert(a) => cmd::volume::convert_cmd(*a),
    };
    if let Err(e) = result {
        eprintln!("fvtool: error: {e}");
        // Library errors repeat their source in their own message; print each cause once.
        let mut last = e.to_string();
        for cause in e.chain().skip(1) {
            let text = cause.to_string();
            if !last.contains(&text) {
                eprintln!("  caused by: {text}");
            }
            last = text;
        }
        std::process::exit(1);
    }
}
