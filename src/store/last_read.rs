//! What a query reads from the database about the place it answers (the place, its annotations,
//! the matched scene's condition), as last read, so that a node on PostgreSQL goes on answering
//! queries from its in-memory index while the database is away.
//!
//! Only a read that fails with [`StoreError::Unavailable`] (or is not tried, because the database
//! did not answer its last check) falls back to this copy; every other read goes to the database
//! and refreshes it. Writes through the same [`Store`] evict what they change, so the copy is never
//! older than this node's own writes; another node's edit reaches it with the next read after the
//! outage. The copy holds the places this node has answered or served since it started, not the
//! whole map: a query for a place first seen during an outage still gets the 503.

use std::collections::HashMap;
use std::sync::{Mutex, MutexGuard};

use super::{AnnotationRecord, PlaceRecord, StoreError};

#[derive(Default)]
pub(crate) struct LastRead {
    places: Mutex<HashMap<u64, Option<PlaceRecord>>>,
    annotations: Mutex<HashMap<u64, Vec<AnnotationRecord>>>,
    /// Per place, the condition of each scene read (scenes never change; they go with the place).
    conditions: Mutex<HashMap<u64, HashMap<u64, Option<String>>>>,
}

fn lock<T>(mutex: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic elsewhere leaves a map that is still a valid map.
    mutex
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// `read`'s answer, kept with `keep`; on `Unavailable`, what `recall` last kept, if anything.
fn through<T: Clone>(
    read: Result<T, StoreError>,
    keep: impl FnOnce(T),
    recall: impl FnOnce() -> Option<T>,
) -> Result<T, StoreError> {
    match read {
        Ok(value) => {
            keep(value.clone());
            Ok(value)
        }
        Err(StoreError::Unavailable(why)) => recall().ok_or(StoreError::Unavailable(why)),
        Err(other) => Err(other),
    }
}

impl LastRead {
    pub fn place(
        &self,
        id: u64,
        read: Result<Option<PlaceRecord>, StoreError>,
    ) -> Result<Option<PlaceRecord>, StoreError> {
        through(
            read,
            |place| {
                lock(&self.places).insert(id, place);
            },
            || lock(&self.places).get(&id).cloned(),
        )
    }

    pub fn annotations(
        &self,
        place: u64,
        read: Result<Vec<AnnotationRecord>, StoreError>,
    ) -> Result<Vec<AnnotationRecord>, StoreError> {
        through(
            read,
            |annotations| {
                lock(&self.annotations).insert(place, annotations);
            },
            || lock(&self.annotations).get(&place).cloned(),
        )
    }

    pub fn condition(
        &self,
        place: u64,
        scene: u64,
        read: Result<Option<String>, StoreError>,
    ) -> Result<Option<String>, StoreError> {
        through(
            read,
            |condition| {
                lock(&self.conditions)
                    .entry(place)
                    .or_default()
                    .insert(scene, condition);
            },
            || {
                lock(&self.conditions)
                    .get(&place)
                    .and_then(|scenes| scenes.get(&scene).cloned())
            },
        )
    }

    pub fn knows_place(&self, id: u64) -> bool {
        lock(&self.places).contains_key(&id)
    }

    pub fn knows_annotations(&self, place: u64) -> bool {
        lock(&self.annotations).contains_key(&place)
    }

    pub fn knows_condition(&self, place: u64, scene: u64) -> bool {
        lock(&self.conditions)
            .get(&place)
            .is_some_and(|scenes| scenes.contains_key(&scene))
    }

    /// The place record changed (or is gone).
    pub fn forget_place(&self, place: u64) {
        lock(&self.places).remove(&place);
    }

    /// The place's annotations changed.
    pub fn forget_annotations(&self, place: u64) {
        lock(&self.annotations).remove(&place);
    }

    /// A scene was added: a "no such scene" read before it must not outlive it.
    pub fn forget_scene(&self, place: u64, scene: u64) {
        if let Some(scenes) = lock(&self.conditions).get_mut(&place) {
            scenes.remove(&scene);
        }
    }

    /// The place is deleted, with everything of it.
    pub fn forget_everything_of(&self, place: u64) {
        self.forget_place(place);
        self.forget_annotations(place);
        lock(&self.conditions).remove(&place);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn place(id: u64, name: &str) -> PlaceRecord {
        PlaceRecord {
            id,
            name: name.into(),
            labels: Vec::new(),
            created_at_ms: 0,
            updated_at_ms: 0,
            location: None,
        }
    }

    fn away() -> StoreError {
        StoreError::Unavailable("down".into())
    }

    #[test]
    fn an_outage_is_answered_from_the_last_read_and_only_an_outage() {
        let last = LastRead::default();
        assert!(matches!(
            last.place(1, Err(away())),
            Err(StoreError::Unavailable(_))
        ));
        assert_eq!(
            last.place(1, Ok(Some(place(1, "dock")))).ok(),
            Some(Some(place(1, "dock")))
        );
        assert_eq!(
            last.place(1, Err(away())).ok(),
            Some(Some(place(1, "dock")))
        );
        // Any other failure is passed on, not papered over.
        assert!(matches!(
            last.place(1, Err(StoreError::Corrupt("bad".into()))),
            Err(StoreError::Corrupt(_))
        ));
        last.condition(1, 7, Ok(Some("winter".into()))).ok();
        assert_eq!(
            last.condition(1, 7, Err(away())).ok(),
            Some(Some("winter".into()))
        );
        assert!(last.condition(1, 8, Err(away())).is_err());
    }

    #[test]
    fn writes_evict_what_they_change() {
        let last = LastRead::default();
        last.place(1, Ok(Some(place(1, "dock")))).ok();
        last.annotations(1, Ok(Vec::new())).ok();
        last.condition(1, 7, Ok(None)).ok();
        last.forget_scene(1, 7);
        assert!(last.condition(1, 7, Err(away())).is_err());
        last.forget_annotations(1);
        assert!(last.annotations(1, Err(away())).is_err());
        assert!(last.place(1, Err(away())).is_ok());
        last.condition(1, 9, Ok(Some("fog".into()))).ok();
        last.forget_everything_of(1);
        assert!(last.place(1, Err(away())).is_err());
        assert!(last.condition(1, 9, Err(away())).is_err());
    }
}
