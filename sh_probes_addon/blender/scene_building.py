"""Scene building blocks in code: materials of one shader node and meshes (boxes, spheres, cylinders,
any bmesh filler). Used by the demo room (``demo_scene``), the benchmark scenes and the tests' truth."""

import bmesh
import bpy
import mathutils

from .compat import node_tree

__all__ = ["cylinder", "diffuse_material", "emission_material", "mesh_object", "slab", "sphere"]


def _material(name, color, shader_type, **inputs):
    """A material of one ``shader_type`` node, its Color ``color`` and its other ``inputs`` set by name."""
    material = bpy.data.materials.new(name)
    material.diffuse_color = tuple(color) + (1.0,)
    tree = node_tree(material)
    tree.nodes.clear()
    shader = tree.nodes.new(shader_type)
    shader.inputs["Color"].default_value = tuple(color) + (1.0,)
    for key, value in inputs.items():
        shader.inputs[key].default_value = value
    output = tree.nodes.new("ShaderNodeOutputMaterial")
    tree.links.new(shader.outputs[0], output.inputs["Surface"])
    return material


def diffuse_material(name, color):
    """A Diffuse BSDF material of ``color``."""
    return _material(name, color, "ShaderNodeBsdfDiffuse")


def mesh_object(collection, name, build, location, material):
    """A mesh object from ``build(bm)`` (a bmesh filler), linked into ``collection``."""
    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    build(bm)
    bm.to_mesh(mesh)
    bm.free()
    mesh.materials.append(material)
    obj = bpy.data.objects.new(name, mesh)
    obj.location = location
    collection.objects.link(obj)
    return obj


def slab(collection, name, lower, upper, material):
    """A closed axis-aligned box from corner ``lower`` to ``upper``, outward normals."""
    centre = [(a + b) / 2.0 for a, b in zip(lower, upper)]
    size = mathutils.Vector([b - a for a, b in zip(lower, upper)])

    def build(bm):
        bmesh.ops.create_cube(bm, size=1.0, matrix=mathutils.Matrix.Diagonal(size.to_4d()))

    return mesh_object(collection, name, build, centre, material)


def sphere(collection, name, centre, radius, material):
    """A smooth UV sphere (32 x 16 segments)."""
    def build(bm):
        bmesh.ops.create_uvsphere(bm, u_segments=32, v_segments=16, radius=radius)
        for face in bm.faces:
            face.smooth = True

    return mesh_object(collection, name, build, centre, material)


def cylinder(collection, name, base, radius, height, material):
    """An upright capped cylinder standing on ``base``: smooth side, flat caps, sharp rims."""
    def build(bm):
        bmesh.ops.create_cone(bm, cap_ends=True, segments=32, radius1=radius, radius2=radius, depth=height,
                              matrix=mathutils.Matrix.Translation((0.0, 0.0, height / 2.0)))
        for face in bm.faces:
            face.smooth = abs(face.normal.z) < 0.5  # smooth side, flat caps
        for edge in bm.edges:  # sharp rims: else Cycles (5.0) smooths the side's normals into the caps, EEVEE not
            edge.smooth = len({face.smooth for face in edge.link_faces}) == 1

    return mesh_object(collection, name, build, base, material)


def emission_material(name, color, strength):
    """A pure emission material of radiance ``color`` * ``strength``."""
    return _material(name, color, "ShaderNodeEmission", Strength=strength)
