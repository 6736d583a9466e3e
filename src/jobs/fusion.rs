//! Modality fusion in the service: which weights omega the map's frames are fused with (SRAL's
//! Eq. 6, see [`FrameTransform`]), and learning them from the map's own scenes at retrain.
//!
//! Off (the default) scores the stored descriptors as they are: each modality block at equal
//! weight, which is exactly what a map described before fusion existed answers with. `learned`
//! runs SRAL (Eq. 5) over frames sampled from the whole map after every training job, labelled
//! by their condition (the paper's choice) or their place; `pinned` uses weights an admin set.

use serde::{Deserialize, Serialize};

use crate::features::{DescriptorConfig, FrameTransform, FusionError};
use crate::solve::{sral_lambda2_max, SralParams};
use crate::store::Store;

use super::modality::learn_modality_weights;

/// At most this many scenes (one middle frame each) enter the SRAL solve of a map.
pub const FUSION_SAMPLE_SCENES: usize = 500;

/// Where the fusion weights come from.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum FusionMode {
    /// Equal weights: the stored descriptors as they are.
    #[default]
    Off,
    /// SRAL weights learned from the map at every retrain.
    Learned,
    /// The admin's `weights`.
    Pinned,
}

/// What the SRAL indicator matrix Y labels a sampled frame with.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum FusionLabels {
    /// The frame's condition (the paper's choice and its reference code's).
    #[default]
    Conditions,
    /// The frame's place.
    Places,
}

/// The fusion settings (persisted; changed with `PUT /v1/admin/settings`).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Default, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FusionSettings {
    #[serde(default)]
    pub mode: FusionMode,
    #[serde(default)]
    pub labels: FusionLabels,
    /// omega per modality, in `descriptor.kinds` order, >= 0 and summing to 1 (mode `pinned`).
    #[serde(default)]
    pub weights: Option<Vec<f64>>,
}

/// Weights learned by the last job that learned them.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct LearnedWeights {
    pub weights: Vec<f64>,
    pub labels: FusionLabels,
    /// Frames the solve saw.
    pub samples: usize,
}

/// The weights the map is fused with, and why.
#[derive(Serialize, Clone, Debug, PartialEq, utoipa::ToSchema)]
pub struct FusionInUse {
    /// Modalities, in frame order.
    pub kinds: Vec<String>,
    /// omega in use, one per modality.
    pub weights: Vec<f64>,
    /// `equal`, `learned` or `pinned`.
    pub source: String,
    /// Why the weights are equal although fusion is on, or how many frames taught them.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

impl FusionSettings {
    /// Checks pinned weights against the modalities of `descriptor` (a typed error naming what is
    /// wrong, never a panic).
    pub fn check(&self, descriptor: &DescriptorConfig) -> Result<(), FusionError> {
        match (&self.weights, self.mode) {
            (Some(weights), _) => FrameTransform::equal(descriptor)
                .with_weights(weights)
                .map(|_| ()),
            (None, FusionMode::Pinned) => Err(FusionError::WeightCount {
                expected: descriptor.kinds.len(),
                got: 0,
            }),
            (None, _) => Ok(()),
        }
    }

    /// The weights in use for these settings and what was learned, and the transform that applies
    /// them (`None` when the weights are equal: the stored descriptors already are that fusion).
    pub fn in_use(
        &self,
        descriptor: &DescriptorConfig,
        learned: Option<&LearnedWeights>,
    ) -> (FusionInUse, Option<FrameTransform>) {
        let equal = FrameTransform::equal(descriptor);
        let kinds: Vec<String> = descriptor.kinds.iter().map(|k| k.to_string()).collect();
        let plain = |note: Option<String>| FusionInUse {
            kinds: kinds.clone(),
            weights: equal.weights.clone(),
            source: "equal".into(),
            note,
        };
        if self.mode == FusionMode::Off {
            return (plain(None), None);
        }
        if descriptor.kinds.len() < 2 {
            return (
                plain(Some(
                    "one modality (descriptor.kinds): nothing to weigh".into(),
                )),
                None,
            );
        }
        let (weights, source, note) = match self.mode {
            FusionMode::Pinned => match &self.weights {
                Some(w) => (w.clone(), "pinned", None),
                None => return (plain(Some("no pinned weights".into())), None),
            },
            _ => match learned {
                Some(l) if l.weights.len() == descriptor.kinds.len() => (
                    l.weights.clone(),
                    "learned",
                    Some(format!(
                        "SRAL over {} frames labelled by {}",
                        l.samples,
                        match l.labels {
                            FusionLabels::Conditions => "condition",
                            FusionLabels::Places => "place",
                        }
                    )),
                ),
                _ => {
                    return (
                        plain(Some("not learned yet: the next retrain learns them".into())),
                        None,
                    )
                }
            },
        };
        match equal.clone().with_weights(&weights) {
            Ok(transform) => (
                FusionInUse {
                    kinds,
                    weights: transform.weights.clone(),
                    source: source.into(),
                    note,
                },
                Some(transform),
            ),
            Err(e) => (plain(Some(format!("weights not usable: {e}"))), None),
        }
    }
}

/// Why SRAL weights could not be learned from a map.
#[derive(Debug, thiserror::Error)]
pub enum LearnError {
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    #[error(transparent)]
    Modality(#[from] super::modality::ModalityError),
    #[error("{0}")]
    Insufficient(String),
}

/// Learns omega from the middle frame of at most [`FUSION_SAMPLE_SCENES`] scenes of the trained
/// places `places`, spread evenly over them, labelled by `labels`.
pub fn learn_map_weights(
    store: &Store,
    places: &[u64],
    descriptor: &DescriptorConfig,
    labels: FusionLabels,
) -> Result<LearnedWeights, LearnError> {
    let frame_len = descriptor.frame_len();
    // Scenes per place from the first few, to spread the sample over the map.
    let per_place = places
        .first()
        .map(|&p| store.scenes_of(p).map(|s| s.len().max(1)))
        .transpose()?
        .unwrap_or(1);
    let wanted_places = (FUSION_SAMPLE_SCENES / per_place).clamp(1, places.len().max(1));
    let mut frames: Vec<(Vec<f32>, String, u64)> = Vec::new();
    for k in 0..wanted_places.min(places.len()) {
        let place = places[k * places.len() / wanted_places];
        for scene in store.scenes_of(place)? {
            if frames.len() >= FUSION_SAMPLE_SCENES {
                break;
            }
            let descriptors = store.scene_descriptors(&scene)?;
            if let Some(middle) = descriptors.get(descriptors.len() / 2) {
                if middle.len() == frame_len {
                    frames.push((middle.clone(), scene.condition.clone(), place));
                }
            }
        }
    }
    let mut classes: Vec<String> = Vec::new();
    let labelled: Vec<(&[f32], usize)> = frames
        .iter()
        .map(|(f, condition, place)| {
            let key = match labels {
                FusionLabels::Conditions => condition.clone(),
                FusionLabels::Places => place.to_string(),
            };
            let class = match classes.iter().position(|c| *c == key) {
                Some(i) => i,
                None => {
                    classes.push(key);
                    classes.len() - 1
                }
            };
            (f.as_slice(), class)
        })
        .collect();
    if classes.len() < 2 {
        return Err(LearnError::Insufficient(format!(
            "{} {} among the sampled frames: SRAL needs two classes",
            classes.len(),
            match labels {
                FusionLabels::Conditions => "condition",
                FusionLabels::Places => "place",
            }
        )));
    }
    // The default lambdas (1) zero W on a small map: the W = 0 threshold grows with the samples
    // per class. So the penalties are set from this sample's own threshold, a tenth of it, and
    // lowered tenfold (twice at most) while they still zero every modality.
    let base = FrameTransform::equal(descriptor);
    let columns: Vec<&[f32]> = labelled.iter().map(|(f, _)| *f).collect();
    let classes_of: Vec<usize> = labelled.iter().map(|(_, c)| *c).collect();
    let mut lambda = 0.1
        * sral_lambda2_max(&columns, &base.lens, &classes_of, classes.len(), 0.0)
            .map_err(super::modality::ModalityError::from)?;
    let mut attempt = 0;
    let weights = loop {
        let params = SralParams {
            lambda1: lambda,
            lambda2: lambda,
            ..SralParams::default()
        };
        match learn_modality_weights(&base, &labelled, classes.len(), &params) {
            Ok(weights) => break weights,
            Err(e) if attempt >= 2 => return Err(e.into()),
            Err(_) => {
                attempt += 1;
                lambda *= 0.1;
            }
        }
    };
    Ok(LearnedWeights {
        weights,
        labels,
        samples: labelled.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::DescriptorKind;

    fn two_modalities() -> DescriptorConfig {
        DescriptorConfig::with_kinds(&[DescriptorKind::Hog, DescriptorKind::Lbp])
    }

    #[test]
    fn off_and_single_modality_maps_use_the_stored_descriptors_as_they_are() {
        let learned = LearnedWeights {
            weights: vec![0.9, 0.1],
            labels: FusionLabels::Conditions,
            samples: 10,
        };
        let off = FusionSettings::default();
        let (view, transform) = off.in_use(&two_modalities(), Some(&learned));
        assert_eq!((view.source.as_str(), transform), ("equal", None));
        let on = FusionSettings {
            mode: FusionMode::Learned,
            ..FusionSettings::default()
        };
        let (view, transform) = on.in_use(&DescriptorConfig::default(), Some(&learned));
        assert!(transform.is_none());
        assert!(view.note.unwrap_or_default().contains("one modality"));
        let (view, transform) = on.in_use(&two_modalities(), Some(&learned));
        assert_eq!(view.source, "learned");
        assert_eq!(transform.map(|t| t.weights), Some(vec![0.9, 0.1]));
        let (view, _) = on.in_use(&two_modalities(), None);
        assert!(view.note.unwrap_or_default().contains("not learned"));
    }

    #[test]
    fn pinned_weights_are_checked() {
        let cfg = two_modalities();
        let pin = |weights: Option<Vec<f64>>| FusionSettings {
            mode: FusionMode::Pinned,
            labels: FusionLabels::Conditions,
            weights,
        };
        assert!(pin(Some(vec![0.25, 0.75])).check(&cfg).is_ok());
        assert!(matches!(
            pin(Some(vec![0.5, 0.6])).check(&cfg),
            Err(FusionError::WeightSum { .. })
        ));
        assert!(matches!(
            pin(Some(vec![1.0])).check(&cfg),
            Err(FusionError::WeightCount { .. })
        ));
        assert!(matches!(
            pin(Some(vec![-0.5, 1.5])).check(&cfg),
            Err(FusionError::InvalidWeight { .. })
        ));
        assert!(pin(None).check(&cfg).is_err());
        let (view, transform) = pin(Some(vec![0.25, 0.75])).in_use(&cfg, None);
        assert_eq!(view.source, "pinned");
        assert_eq!(transform.map(|t| t.weights), Some(vec![0.25, 0.75]));
    }
}
