//! Hand-built OpenAPI schemas that the `ToSchema` derives cannot express (raw bodies, bounded
//! 3-tuples), named by the request types and assembled into `/openapi.json` by
//! [`super::openapi`].

use utoipa::openapi::schema::{Array, ObjectBuilder, Type};

use crate::response::triple_list;

// A schema only: nothing is built from it.
/// Raw bytes: a protobuf message, or a mesh file.
#[derive(utoipa::ToSchema)]
#[schema(value_type = String, format = Binary)]
pub struct Binary(pub Vec<u8>);

/// `JsonMesh.vertices`.
pub(crate) fn vertices_schema() -> Array {
    triple_list(
        ObjectBuilder::new().schema_type(Type::Number),
        "Vertex positions `[x, y, z]`.",
    )
}

/// `JsonMesh.faces`.
pub(crate) fn faces_schema() -> Array {
    triple_list(
        ObjectBuilder::new()
            .schema_type(Type::Integer)
            .minimum(Some(0)),
        "Triangles as 0-based vertex indices `[a, b, c]`.",
    )
}
