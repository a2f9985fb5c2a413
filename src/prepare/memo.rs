//! Per-shape values a method computes on first use and keeps with the shape, one slot per type.
//!
//! A [`crate::prepare::PreparedShape`] is shared (`Arc`) between requests and cached; methods
//! that derive further per-shape data from it (the axiomatic method's reduced operators) store it
//! here instead of recomputing it per pair. The shape does not know the methods: a slot is keyed
//! by the value's type, owned by the module that defines that type.

use std::any::{Any, TypeId};
use std::sync::{Arc, Mutex};

/// Type-keyed, set-once slots. `get` and `get_or_insert` are `O(slots)` (one or two in practice).
#[derive(Default)]
pub struct ShapeMemo {
    slots: Mutex<Vec<(TypeId, Arc<dyn Any + Send + Sync>)>>,
}

impl ShapeMemo {
    /// The value stored for type `T`, if any.
    pub fn get<T: Any + Send + Sync>(&self) -> Option<Arc<T>> {
        let slots = self.slots.lock().unwrap_or_else(|p| p.into_inner());
        slots
            .iter()
            .find(|(id, _)| *id == TypeId::of::<T>())
            .and_then(|(_, v)| v.clone().downcast::<T>().ok())
    }

    /// Stores `value` for type `T` unless one is stored already, and returns the stored one
    /// (two threads computing the same value concurrently keep the first).
    pub fn get_or_insert<T: Any + Send + Sync>(&self, value: Arc<T>) -> Arc<T> {
        let mut slots = self.slots.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(existing) = slots
            .iter()
            .find(|(id, _)| *id == TypeId::of::<T>())
            .and_then(|(_, v)| v.clone().downcast::<T>().ok())
        {
            return existing;
        }
        slots.push((TypeId::of::<T>(), value.clone()));
        value
    }
}

impl Clone for ShapeMemo {
    /// A clone shares the stored values (they are immutable once set).
    fn clone(&self) -> Self {
        let slots = self.slots.lock().unwrap_or_else(|p| p.into_inner());
        Self {
            slots: Mutex::new(slots.clone()),
        }
    }
}

impl std::fmt::Debug for ShapeMemo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let n = self.slots.lock().map(|s| s.len()).unwrap_or(0);
        f.debug_struct("ShapeMemo").field("slots", &n).finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slots_are_per_type_and_set_once() {
        let memo = ShapeMemo::default();
        assert!(memo.get::<u32>().is_none());
        assert_eq!(*memo.get_or_insert(Arc::new(7u32)), 7);
        assert_eq!(
            *memo.get_or_insert(Arc::new(9u32)),
            7,
            "the first value stays"
        );
        assert_eq!(*memo.get_or_insert(Arc::new(1.5f64)), 1.5);
        assert_eq!(memo.get::<u32>().as_deref(), Some(&7));
        assert_eq!(memo.get::<f64>().as_deref(), Some(&1.5));
        assert!(memo.get::<i64>().is_none());
    }
}
