//! `touchwalker-server`: the motion server and its tools.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use touchwalker_server::dataset;

#[derive(Parser)]
#[command(name = "touchwalker-server", version, about = "TouchWalker motion server and tools")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Training data from motion capture.
    Dataset {
        #[command(subcommand)]
        command: DatasetCommand,
    },
}

#[derive(Subcommand)]
enum DatasetCommand {
    /// Build MotionNet training tensors and their manifest from BVH clips.
    Build {
        /// BVH files (.bvh, .bvh.gz) or directories of them.
        #[arg(long, required = true, num_args = 1..)]
        bvh: Vec<PathBuf>,
        /// Skeleton profile: `bandai`, `lafan1` or a .toml file.
        #[arg(long, default_value = "bandai")]
        profile: String,
        /// Output directory (dataset.safetensors + manifest.json).
        #[arg(long)]
        out: PathBuf,
        /// Also add a left/right mirrored copy of every clip.
        #[arg(long)]
        mirror: bool,
    },
    /// Print the feature layout for the skeleton of a BVH file.
    Layout {
        /// A BVH file whose skeleton to lay out.
        #[arg(long)]
        bvh: PathBuf,
        /// Skeleton profile.
        #[arg(long, default_value = "bandai")]
        profile: String,
    },
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Dataset { command: DatasetCommand::Build { bvh, profile, out, mirror } } => {
            let started = std::time::Instant::now();
            let options = dataset::BuildOptions { inputs: bvh, profile, out_dir: out.clone(), mirror, progress: true };
            let summary = dataset::build(&options)?;
            print!("{}", summary.describe());
            println!("wrote {} in {:.1} s", out.display(), started.elapsed().as_secs_f32());
        }
        Command::Dataset { command: DatasetCommand::Layout { bvh, profile } } => {
            let profile = touchwalker_motion::SkeletonProfile::resolve(&profile)?;
            let motion = profile.motion_from_bvh(&touchwalker_motion::read_bvh_file(&bvh)?)?;
            print!("{}", touchwalker_motion::FeatureLayout::new(&motion.skeleton.names).describe());
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
