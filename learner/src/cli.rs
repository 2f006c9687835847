//! The `cpl-learner` command line, here rather than in the binary so tests
//! can parse what deploy/ runs with the real parser.

use std::path::PathBuf;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "cpl-learner", version, about = "cpl learner: DQN/QMIX updates and the CPL curriculum")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(clap::Args)]
pub struct RunArgs {
    /// TOML config (see configs/); defaults apply to anything left out.
    /// Without it: configs/cpl-8.toml (built in) for 14 minutes into
    /// runs/default, which ends with an 8-agent team network.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override run.out_dir.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue the run in the output folder (a new one if it holds none).
    #[arg(long, conflicts_with = "fresh")]
    pub resume: bool,
    /// With --resume: go on as a branch of the run, taking every setting the
    /// config now changes (logged) except those that shape the networks.
    /// For forking a checkpoint into an experiment; copy it to a new folder
    /// first, as the branch's own config replaces the run's.
    #[arg(long, requires = "resume")]
    pub branch: bool,
    /// Delete the run in the output folder, then start a new one.
    #[arg(long)]
    pub fresh: bool,
    /// Stop this invocation after this many seconds (run.time_limit_secs
    /// stays the run's total over all its sessions).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub time_limit: Option<u64>,
    /// Override train.seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override one setting, as `section.key=value` in TOML
    /// (`--set train.n_step=4 --set env.density_max=0.3`); after --config,
    /// before --out and --seed.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

#[derive(Subcommand)]
pub enum Command {
    /// Train with local actors (the embedded default): `run.actors` actor
    /// processes over `transport.kind` (iceoryx2 unless set otherwise).
    Train {
        #[command(flatten)]
        run: RunArgs,
    },
    /// Run the learner alone and train on what actors that join send.
    Serve {
        #[command(flatten)]
        run: RunArgs,
        /// Listen for gRPC actors (and stats) here, e.g. 0.0.0.0:50051.
        #[arg(long)]
        grpc: Option<String>,
        /// Serve iceoryx2 actors on this host under this run name.
        #[arg(long)]
        shm: Option<String>,
        /// A file holding the token actors must present (or set CPL_TOKEN).
        #[arg(long)]
        token_file: Option<PathBuf>,
        /// PEM certificate for gRPC over TLS (with --tls-key).
        #[arg(long, requires = "tls_key")]
        tls_cert: Option<PathBuf>,
        /// PEM private key for gRPC over TLS.
        #[arg(long, requires = "tls_cert")]
        tls_key: Option<PathBuf>,
    },
    /// Print a learner's training stats.
    Stats {
        /// The learner's gRPC address.
        #[arg(long, default_value = "http://127.0.0.1:50051")]
        addr: String,
        /// Keep printing as the stats change.
        #[arg(long)]
        watch: bool,
        /// PEM certificate to trust for an https:// learner.
        #[arg(long)]
        tls_ca: Option<PathBuf>,
    },
    /// Ask a learner's gRPC health service whether it is serving; exits 0
    /// if so and 1 if not (a container's healthcheck or probe).
    Health {
        /// The learner's gRPC address.
        #[arg(long, default_value = "http://127.0.0.1:50051")]
        addr: String,
        /// The service to ask about: "" (the whole server), cpl.v1.Learner
        /// or cpl.v1.Stats.
        #[arg(long, default_value = "")]
        service: String,
        /// PEM certificate to trust for an https:// learner.
        #[arg(long)]
        tls_ca: Option<PathBuf>,
        /// Seconds to wait for an answer.
        #[arg(long, default_value_t = 3)]
        timeout: u64,
    },
    /// Say what a run folder's replay log holds: records on disk, retired
    /// ones, duplicates and torn tails, beside the checkpoint's counts.
    Log {
        /// The run folder (run.out_dir).
        #[arg(long)]
        run: PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Draw learning curves as SVG: SR, CA, MS, loss and mean Q against
    /// episodes and wall clock, the stage changes marked; one colour per
    /// input, for comparing runs.
    Plot {
        /// Run folders (their curve.csv) or curve files.
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
        /// The SVG to write (default: curves.svg in the first run folder,
        /// or the first curve file's name with .svg).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Print the default config as TOML.
    DefaultConfig,
    /// One actor process, as `cpl-actor run` (what `train` starts).
    #[command(hide = true)]
    RunActor(cpl_actor::serve::RunArgs),
}
