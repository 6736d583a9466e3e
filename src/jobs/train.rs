//! Training one place: scene features from stored descriptors, LORS, template selection, model stored.

use crate::features::sequence_feature;
use crate::solve::{solve_lors, LorsParams, LorsSolution};
use crate::store::{ModelRecord, SceneRecord, Store, StoreError};

use super::index::Template;

/// Why a place could not be trained.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("scene feature: {0}")]
    Feature(#[from] crate::features::FeatureError),
    #[error("LORS: {0}")]
    Lors(#[from] crate::solve::LorsError),
}

/// What a training run needs besides the data.
#[derive(Clone, Copy, Debug)]
pub struct TrainParams {
    pub lambda: f64,
    pub gamma: f64,
    pub max_iter: usize,
    pub frames_per_scene: usize,
    pub frame_len: usize,
}

/// Outcome of training one place.
pub enum Trained {
    /// Model stored; these are the kept templates.
    Model(Box<ModelRecord>, Vec<Template>),
    /// The place has no usable scene (or was deleted): it has no templates.
    Nothing,
}

/// The template feature of a scene: its frames padded cyclically (or cut) to `frames` frames, then
/// [`sequence_feature`]. Padding by repetition keeps a short scene's feature a valid unit vector whose
/// aligned cosine with a burst of its own frames is unchanged.
pub fn scene_feature(descriptors: &[Vec<f32>], frames: usize) -> Result<Vec<f32>, TrainError> {
    if descriptors.is_empty() {
        return Err(TrainError::Feature(
            crate::features::FeatureError::EmptySequence,
        ));
    }
    let padded: Vec<Vec<f32>> = (0..frames)
        .map(|i| descriptors[i % descriptors.len()].clone())
        .collect();
    Ok(sequence_feature(&padded)?)
}

/// Features of the scenes whose descriptors have the configured length (others were computed with a
/// different descriptor configuration and are skipped).
pub fn scene_features(
    store: &Store,
    scenes: &[SceneRecord],
    params: &TrainParams,
) -> Result<Vec<(u64, Vec<f32>)>, TrainError> {
    let mut out = Vec::with_capacity(scenes.len());
    for scene in scenes {
        if scene.descriptor_len as usize != params.frame_len {
            tracing::warn!(
                scene = scene.id,
                descriptor_len = scene.descriptor_len,
                expected = params.frame_len,
                "skipping a scene described with another descriptor configuration"
            );
            continue;
        }
        let descriptors = store.scene_descriptors(scene)?;
        out.push((
            scene.id,
            scene_feature(&descriptors, params.frames_per_scene)?,
        ));
    }
    Ok(out)
}

/// Kept scene indices for `gamma` from a stored model (no solve).
pub fn reselect(model: &ModelRecord, gamma: f64) -> Result<Vec<usize>, TrainError> {
    let solution = LorsSolution {
        w: Vec::new(),
        rho: model.rho.clone(),
        objective: Vec::new(),
        iterations: model.iterations,
        converged: model.converged,
        method: crate::solve::LorsMethod::default(),
        lambda: model.lambda,
        gram_row_sums: if model.gram_row_sums.len() == model.rho.len() {
            model.gram_row_sums.clone()
        } else {
            vec![1.0; model.rho.len()]
        },
    };
    Ok(solution.select_templates(gamma)?)
}

/// LORS over a place's scene features and the templates kept at `params.gamma` (indices into
/// `features`): the learning part of [`train_place`], also what `placerec eval`'s `service`
/// row runs.
pub fn learn_templates(
    features: &[(u64, Vec<f32>)],
    params: &TrainParams,
    pool: &rayon::ThreadPool,
) -> Result<(LorsSolution, Vec<usize>), TrainError> {
    let lors = LorsParams {
        lambda: params.lambda,
        max_iter: params.max_iter,
        ..LorsParams::default()
    };
    let solution = pool.install(|| {
        let columns: Vec<&[f32]> = features.iter().map(|(_, f)| f.as_slice()).collect();
        solve_lors(&columns, &lors)
    })?;
    let kept = solution.select_templates(params.gamma)?;
    Ok((solution, kept))
}

/// Trains `place` and stores its model; `pool` bounds the CPU the solve may use.
///
/// With `job` set, the place is also recorded as finished in that job's progress, in the same transaction
/// as its model, and nothing is flushed: the caller flushes (many places at once). Without, the model is
/// durable on return. A failed place (an `Err` other than a store error) is recorded by neither.
pub fn train_place(
    store: &Store,
    place: u64,
    params: &TrainParams,
    pool: &rayon::ThreadPool,
    job: Option<u64>,
) -> Result<Trained, TrainError> {
    // Read the generation before the scenes: an upload after this point keeps the place dirty.
    let generation = store.dirty_generation(place)?;
    if store.get_place(place)?.is_none() {
        record_nothing(store, job, place)?;
        return Ok(Trained::Nothing);
    }
    let scenes = store.scenes_of(place)?;
    let features = scene_features(store, &scenes, params)?;
    if features.is_empty() {
        match job {
            Some(job) => store.remove_model_in_job(job, place, generation)?,
            None => store.remove_model(place, generation)?,
        }
        return Ok(Trained::Nothing);
    }
    let started = std::time::Instant::now();
    let (solution, kept) = learn_templates(&features, params, pool)?;
    let train_ms = u64::try_from(started.elapsed().as_millis()).unwrap_or(u64::MAX);
    let templates: Vec<Template> = kept
        .iter()
        .filter_map(|&i| features.get(i).cloned())
        .collect();
    let model = ModelRecord {
        place,
        scene_ids: features.iter().map(|(id, _)| *id).collect(),
        w: solution.w,
        rho: solution.rho,
        kept,
        lambda: params.lambda,
        gamma: params.gamma,
        gram_row_sums: solution.gram_row_sums,
        objective: solution.objective,
        iterations: solution.iterations,
        converged: solution.converged,
        trained_at_ms: crate::store::now_ms(),
        train_ms,
    };
    let stored = match job {
        Some(job) => store.put_model_in_job(job, &model, generation),
        None => store.put_model(&model, generation),
    };
    match stored {
        Ok(()) => Ok(Trained::Model(Box::new(model), templates)),
        // Deleted while training: nothing to publish.
        Err(StoreError::NotFound { .. }) => {
            record_nothing(store, job, place)?;
            Ok(Trained::Nothing)
        }
        Err(e) => Err(e.into()),
    }
}

/// Records a place of `job` that had nothing to train (it no longer exists).
fn record_nothing(store: &Store, job: Option<u64>, place: u64) -> Result<(), StoreError> {
    match job {
        Some(job) => store.record_job_place(job, place, None),
        None => Ok(()),
    }
}

/// The kept templates of a stored model, recomputed from the stored descriptors.
pub fn model_templates(
    store: &Store,
    model: &ModelRecord,
    params: &TrainParams,
) -> Result<Vec<Template>, TrainError> {
    let mut scenes = Vec::new();
    for scene_id in model.kept_scene_ids() {
        if let Some(scene) = store.get_scene(model.place, scene_id)? {
            scenes.push(scene);
        }
    }
    scene_features(store, &scenes, params)
}
