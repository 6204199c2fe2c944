//! serde's `skip_serializing_if` for optional fields whose default means "absent": a config
//! key or a metric left out when it holds its default, so older files read and write alike.

/// Whether `v` is its type's default (0 for numbers).
pub fn is_zero<T: Default + PartialEq>(v: &T) -> bool {
    *v == T::default()
}
