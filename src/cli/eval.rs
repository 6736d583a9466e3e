//! `placerec eval`: the LORS evaluation protocol on a folder dataset (one sub-folder per
//! condition, files sorted by name, the same index is the same place).
//!
//! Conditions with different frame counts are cut to the smallest count (a warning is printed
//! and stored in results.json).

use std::path::PathBuf;

use anyhow::{bail, Context};

use crate::cli::synth::parse_size;
use crate::eval::fomp_rows::{FitTargets, FompOptions};
use crate::eval::geo_rows::GeoOptions;
use crate::eval::protocol::{run_eval, EvalOptions, SeqSlamOptions, SeqSlamReference};
use crate::eval::report::{markdown, write_outputs};
use crate::eval::rerank_rows::RerankOptions;
use crate::eval::two_stage::{StageOneSpec, TwoStageOptions};
use crate::eval::verified_rows::VerifyOptions;
use crate::features::panorama::ViewModality;
use crate::features::{DescriptorConfig, DescriptorKind, Prenormalise};
use crate::recognize::CompactConfig;
use crate::recognize::RowPrecision;

/// Arguments of `placerec eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// Dataset folder with one sub-folder of images per condition.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Training conditions (comma-separated sub-folder names).
    #[arg(long, value_delimiter = ',', required = true)]
    pub train: Vec<String>,
    /// Query condition (must not be a training condition).
    #[arg(long)]
    pub query: String,
    /// Sequence length f: frames per template and per query.
    #[arg(long, default_value_t = 1)]
    pub seq_len: usize,
    /// LORS lambda (weight of the l2,1 penalty).
    #[arg(long, default_value_t = 1.0)]
    pub lambda: f64,
    /// Representativeness thresholds to evaluate (comma-separated, each in (0, 1]).
    #[arg(long, value_delimiter = ',', default_value = "0.5,0.7,0.9,1.0")]
    pub gamma: Vec<f64>,
    /// Frame descriptors (comma-separated: hog, lbp, gist, colour, seqslam).
    #[arg(long, value_delimiter = ',', default_value = "hog")]
    pub descriptors: Vec<String>,
    /// Ground-truth tolerance in frames.
    #[arg(long, default_value_t = 1)]
    pub tolerance: usize,
    /// Frames between consecutive places.
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Use at most this many places (the first ones).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Output folder for results.json, results.md, pr.svg and gamma.svg.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Resample frames to WIDTHxHEIGHT before describing them.
    #[arg(long)]
    pub size: Option<String>,
    /// HOG working size WIDTHxHEIGHT; "auto" = 64 wide with the frames' aspect ratio (height a
    /// multiple of 8).
    #[arg(long, default_value = "auto")]
    pub hog_size: String,
    /// SeqSLAM reference traverse: "first" (the first training condition), a training condition
    /// name, "best" (each tried, best PR-AUC reported), "all" (each reported) or "none".
    #[arg(long, default_value = "first")]
    pub seqslam_reference: String,
    /// SeqSLAM line length in frames (default: the sequence length f).
    #[arg(long)]
    pub seqslam_len: Option<usize>,
    /// SeqSLAM local contrast enhancement window in reference frames (0 = off).
    #[arg(long, default_value_t = 10)]
    pub seqslam_window: usize,
    /// Also answer every query with the compact two-stage search, for every template method:
    /// comma-separated stage-one configs DIM:KIND, DIM = random-projection dimension per compact
    /// row (0 = no projection), KIND = int8 or f32, e.g. "512:int8,256:int8,128:int8,0:int8";
    /// an optional ":COARSE@PLACES" (e.g. "512:int8:128@1000") adds the coarse-to-fine prefix scan
    /// of COARSE dimensions that passes PLACES places on (the service's index.compact_coarse_*).
    /// Each config adds one row per --shortlist size with R@1, R@5, PR-AUC, their change against
    /// the exact scan of the same templates, and the bytes stage one streams.
    #[arg(long, value_delimiter = ',')]
    pub two_stage: Vec<String>,
    /// Two-stage shortlist sizes (comma-separated, each >= 2): places stage one passes to the
    /// exact re-ranking [default: 50, the library's CompactConfig default].
    #[arg(long, value_delimiter = ',', requires = "two_stage")]
    pub shortlist: Vec<usize>,
    /// With --two-stage and --seq-len > 1: also single-frame queries (the middle frame of each
    /// query window against the f-frame templates, compact form per frame), exact and two-stage.
    #[arg(long, requires = "two_stage")]
    pub two_stage_single_frame: bool,
    /// Precision of the template methods' index rows: "f32" or "int8" (each frame quantised on
    /// its own scale and read back, as int8 storage would keep it), to measure the recall cost of
    /// leaner rows. The study keeps f32; the `service` row keeps its rows as the server does
    /// (`--service-set index.exact_rows=int8` stores them in int8).
    #[arg(long, default_value = "f32")]
    pub exact_rows: RowPrecision,
    /// Decode frames to gray as the service does when no descriptor reads colour (a JPEG's luma
    /// plane alone, no colour conversion), to measure what that decode does to recall; colour
    /// descriptors then see gray. PNG frames decode alike either way.
    #[arg(long)]
    pub gray_decode: bool,
    /// Pre-normalisation of the gray frame before the run's descriptors: "clahe" or "none"
    /// [default: the service's, `descriptor.prenormalise`]. The `service` row always uses the
    /// service's default.
    #[arg(long)]
    pub prenormalise: Option<Prenormalise>,
    /// A setting of the `service` row as PATH=VALUE, the way `serve --set` takes it (repeatable),
    /// e.g. `--service-set descriptor.prenormalise=none`; without it the row runs the defaults.
    #[arg(long = "service-set", value_name = "PATH=VALUE")]
    pub service_set: Vec<String>,
    /// Skip the recognition-quality study (modality weightings, map-level centering,
    /// hub-corrected scoring, calibration), which runs by default.
    #[arg(long)]
    pub no_study: bool,
    /// Second-stage rows on the "all templates" ranking (comma-separated): "halge",
    /// "hierarchical".
    #[arg(long, value_delimiter = ',')]
    pub rerank: Vec<String>,
    /// Places of the first stage that --rerank re-scores.
    #[arg(long, default_value_t = 10)]
    pub rerank_shortlist: usize,
    /// Rows of family "verified": geometric verification (local features and RANSAC, as the
    /// service's `matching.verify = rerank`) of the "all templates" shortlist.
    #[arg(long)]
    pub verify: bool,
    /// Places --verify verifies per query.
    #[arg(long, default_value_t = 5)]
    pub verify_top_n: usize,
    /// Frames whose short side is below this many pixels are enlarged to it before --verify
    /// detects features (0: as they are).
    #[arg(long, default_value_t = 0)]
    pub verify_min_side: u32,
    /// Rows of family "geo": the geo prior and filter with query positions drawn this many metres
    /// (sigma, comma-separated) around the truth. Needs the dataset's positions.json (placerec
    /// synth writes one).
    #[arg(long = "gps-noise-m", value_delimiter = ',')]
    pub gps_noise_m: Vec<f64>,
    /// Requested dimension r of the HALGE projections [default: the solver's].
    #[arg(long)]
    pub halge_rank: Option<usize>,
    /// Ridge on the HALGE constraint, >= 0 [default: the solver's].
    #[arg(long)]
    pub halge_ridge: Option<f64>,
    /// Do not centre HALGE's nodes and queries on the map mean.
    #[arg(long)]
    pub halge_no_center: bool,
    /// FOMP rows (family "fomp") on a panorama dataset (`placerec synth --panorama --depth`):
    /// learned view and modality weights, rotation search, ablations and phone frames.
    #[arg(long)]
    pub fomp: bool,
    /// FOMP views per 360 degrees.
    #[arg(long, default_value_t = 18, requires = "fomp")]
    pub fomp_views: usize,
    /// FOMP modalities (comma-separated): hog, lbp, gist, colour, depth-hog, depth-lbp,
    /// depth-gist.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "hog,depth-hog",
        requires = "fomp"
    )]
    pub fomp_modalities: Vec<String>,
    /// FOMP lambda1 (cone norm).
    #[arg(long, default_value_t = 0.1, requires = "fomp")]
    pub fomp_lambda1: f64,
    /// FOMP lambda2 (modality norm).
    #[arg(long, default_value_t = 0.05, requires = "fomp")]
    pub fomp_lambda2: f64,
    /// Places the FOMP weights are learned from.
    #[arg(long, default_value_t = 100, requires = "fomp")]
    pub fomp_fit_places: usize,
    /// Classes of the FOMP fit's indicator: "places" (one per place) or "conditions" (one per
    /// training condition, the paper's scenarios).
    #[arg(long, default_value = "places", requires = "fomp")]
    pub fomp_targets: String,
    /// Places FOMP's rotation-invariant first stage passes to the rotation search.
    #[arg(long, default_value_t = 20, requires = "fomp")]
    pub fomp_shortlist: usize,
    /// Horizontal field of view of the FOMP phone-frame queries, degrees.
    #[arg(long, default_value_t = 60.0, requires = "fomp")]
    pub phone_fov: f32,
}

/// 64 pixels wide (HOG's Nordland default) with the frame's aspect ratio, height a multiple of 8.
fn auto_hog_size(width: u32, height: u32) -> (u32, u32) {
    let h = (64.0 * height as f64 / width.max(1) as f64 / 8.0)
        .round()
        .max(2.0) as u32
        * 8;
    (64, h)
}

/// SeqSLAM thumbnail: 32 wide with the frame's aspect ratio.
fn auto_seqslam_size(width: u32, height: u32) -> (u32, u32) {
    let h = (32.0 * height as f64 / width.max(1) as f64)
        .round()
        .max(4.0) as u32;
    (32, h)
}

fn first_frame_size(dataset: &std::path::Path, condition: &str) -> anyhow::Result<(u32, u32)> {
    let ds = crate::eval::dataset::FolderDataset::open(dataset)?;
    let folder = ds.condition(condition)?;
    let path = folder
        .files
        .first()
        .with_context(|| format!("condition {condition} has no frames"))?;
    let (w, h) =
        image::image_dimensions(path).with_context(|| format!("cannot read {}", path.display()))?;
    Ok((w, h))
}

pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let kinds: Vec<DescriptorKind> = args
        .descriptors
        .iter()
        .map(|k| k.parse::<DescriptorKind>())
        .collect::<Result<_, _>>()
        .context("bad --descriptors")?;
    let size = args.size.as_deref().map(parse_size).transpose()?;
    let Some(first_train) = args.train.first() else {
        bail!("--train needs at least one condition")
    };
    let (width, height) = match size {
        Some(s) => s,
        None => first_frame_size(&args.dataset, first_train)?,
    };
    let mut descriptors = DescriptorConfig::with_kinds(&kinds);
    descriptors.hog.working_size = Some(if args.hog_size == "auto" {
        auto_hog_size(width, height)
    } else {
        parse_size(&args.hog_size)?
    });
    descriptors.seqslam.working_size = auto_seqslam_size(width, height);
    if let Some(p) = args.prenormalise {
        descriptors.prenormalise = p;
    }
    let reference = match args.seqslam_reference.as_str() {
        "first" => SeqSlamReference::First,
        "best" => SeqSlamReference::Best,
        "all" => SeqSlamReference::All,
        "none" => SeqSlamReference::None,
        name => SeqSlamReference::Condition(name.to_string()),
    };
    let stage_one = args
        .two_stage
        .iter()
        .map(|s| s.parse::<StageOneSpec>())
        .collect::<Result<Vec<_>, _>>()?;
    let shortlists = if args.shortlist.is_empty() {
        vec![CompactConfig::default().shortlist]
    } else {
        args.shortlist.clone()
    };
    let mut rerank = RerankOptions {
        shortlist: args.rerank_shortlist,
        ..RerankOptions::default()
    };
    if let Some(rank) = args.halge_rank {
        if rank < 1 {
            bail!("--halge-rank must be at least 1");
        }
        rerank.rank = rank;
    }
    if let Some(ridge) = args.halge_ridge {
        if !(ridge.is_finite() && ridge >= 0.0) {
            bail!("--halge-ridge must be a finite number >= 0");
        }
        rerank.ridge = ridge;
    }
    rerank.center = !args.halge_no_center;
    for mode in &args.rerank {
        match mode.trim() {
            "halge" => rerank.halge = true,
            "hierarchical" => rerank.hierarchical = true,
            other => bail!("unknown --rerank {other:?}; known: halge, hierarchical"),
        }
    }
    if rerank.shortlist < 1 {
        bail!("--rerank-shortlist must be at least 1");
    }
    let mut fomp = FompOptions {
        enabled: args.fomp,
        fit_places: args.fomp_fit_places,
        shortlist: args.fomp_shortlist,
        phone_fov: args.phone_fov,
        ..FompOptions::default()
    };
    fomp.panorama.views = args.fomp_views;
    fomp.panorama.modalities = args
        .fomp_modalities
        .iter()
        .map(|m| m.parse::<ViewModality>())
        .collect::<Result<_, _>>()
        .context("bad --fomp-modalities")?;
    fomp.targets = match args.fomp_targets.trim() {
        "places" => FitTargets::Places,
        "conditions" => FitTargets::Conditions,
        other => bail!("unknown --fomp-targets {other:?}; known: places, conditions"),
    };
    fomp.params.lambda1 = args.fomp_lambda1;
    fomp.params.lambda2 = args.fomp_lambda2;
    if args.fomp {
        fomp.panorama.validate().context("bad --fomp-*")?;
        if !(args.phone_fov > 0.0 && args.phone_fov < 180.0) {
            bail!("--phone-fov must be in (0, 180) degrees");
        }
    }
    let opts = EvalOptions {
        dataset: args.dataset.clone(),
        train: args.train.iter().map(|t| t.trim().to_string()).collect(),
        query: args.query.trim().to_string(),
        seq_len: args.seq_len,
        lambda: args.lambda,
        gammas: args.gamma.clone(),
        descriptors,
        tolerance: args.tolerance,
        stride: args.stride,
        limit: args.limit,
        size,
        seqslam: SeqSlamOptions {
            reference,
            seq_len: args.seqslam_len.unwrap_or(args.seq_len),
            enhance_window: args.seqslam_window,
            velocities: vec![0.8, 0.9, 1.0, 1.1, 1.2],
        },
        two_stage: TwoStageOptions {
            stage_one,
            shortlists,
            single_frame: args.two_stage_single_frame,
        },
        study: !args.no_study,
        service_overrides: args
            .service_set
            .iter()
            .map(|pair| super::setting_pair("--service-set", pair))
            .collect::<anyhow::Result<_>>()?,
        rerank,
        fomp,
        verify: VerifyOptions {
            enabled: args.verify,
            top_n: args.verify_top_n,
            min_side: args.verify_min_side,
        },
        geo: GeoOptions {
            noise_m: args.gps_noise_m.clone(),
        },
        exact_rows: args.exact_rows,
        gray_decode: args.gray_decode,
    };
    let report = run_eval(&opts)?;
    for w in &report.dataset.warnings {
        eprintln!("warning: {w}");
    }
    println!("{}", markdown(&report));
    if let Some(out) = &args.out {
        let written = write_outputs(&report, out)?;
        for path in written {
            eprintln!("wrote {}", path.display());
        }
    }
    Ok(())
}
