"""A small helper that adds shader math nodes to a node tree; the preview's node graphs are built with it.

Sockets are looked up by identifier, never by position: Blender 5.2 stopped listing hidden sockets, so
positions shift between versions and between a node's modes (docs/preview.md, "Cost and structure").

EEVEE keeps a material's node constants in one uniform block, which Blender 4.5's EEVEE caps at 64 KB
(docs/preview.md, "EEVEE's uniform block"): every unlinked input that shows its value (a vector 16 bytes,
used or not, once per instance of a group) and the mapping matrix of every image texture whose mapping
was never set (96 bytes). So the nodes made here hide their unlinked inputs' values (EEVEE then compiles
them as constants) and set their textures' mapping (an identity then costs nothing). Cycles is unaffected.
"""

import bpy

__all__ = ["NodeBuilder", "socket"]

_MATH_INPUTS = ("Value", "Value_001", "Value_002")
_VECTOR_INPUTS = ("Vector", "Vector_001", "Vector_002")
_VECTOR_VALUE_OPERATIONS = ("DOT_PRODUCT", "LENGTH", "DISTANCE")


def socket(sockets, identifier):
    """The socket of ``sockets`` (a node's inputs or outputs) with this identifier."""
    for candidate in sockets:
        if candidate.identifier == identifier:
            return candidate
    raise KeyError(f"no socket {identifier!r} among {[candidate.identifier for candidate in sockets]}")


class NodeBuilder:
    """Adds nodes to ``tree``; operands are sockets or constants. ``stage`` sets the column new nodes go in."""

    def __init__(self, tree):
        self.tree = tree
        self.stage = 0
        self._rows = {}

    def node(self, idname, **settings):
        node = self.tree.nodes.new(idname)
        node.hide = True  # the generated graph is large: collapsed nodes keep it legible
        for key, value in settings.items():
            setattr(node, key, value)
        row = self._rows.get(self.stage, 0)
        self._rows[self.stage] = row + 1
        node.location = (260.0 * self.stage, -160.0 * row)
        return node

    def feed(self, target, value):
        """Link the socket ``value`` into ``target``, or set ``target``'s default to the constant ``value``."""
        if isinstance(value, bpy.types.NodeSocket):
            self.tree.links.new(value, target)
        else:
            target.default_value = value

    def feed_inputs(self, node, values):
        """Feed ``node``'s inputs by identifier: ``values`` maps identifier -> socket or constant."""
        for identifier, value in values.items():
            self.feed(socket(node.inputs, identifier), value)

    def compute(self, idname, values, **settings):
        """A math node ``idname`` with its inputs fed from ``values`` (see feed_inputs) and every input left
        unlinked, used or not, a shader constant (hide_value) rather than a uniform."""
        node = self.node(idname, **settings)
        self.feed_inputs(node, values)
        for target in node.inputs:
            if not target.is_linked:
                target.hide_value = True
        return node

    def math(self, operation, *operands):
        """Float socket: the Math node ``operation`` of 1 to 3 operands."""
        node = self.compute("ShaderNodeMath", dict(zip(_MATH_INPUTS, operands)), operation=operation)
        return socket(node.outputs, "Value")

    def vector(self, operation, *operands, scale=None):
        """Socket: the Vector Math node ``operation`` of 1 to 3 vector operands (and a float ``scale``
        for SCALE); a float socket for DOT_PRODUCT, LENGTH and DISTANCE, else a vector."""
        values = dict(zip(_VECTOR_INPUTS, operands))
        if scale is not None:
            values["Scale"] = scale
        node = self.compute("ShaderNodeVectorMath", values, operation=operation)
        return socket(node.outputs, "Value" if operation in _VECTOR_VALUE_OPERATIONS else "Vector")

    def combine(self, x, y, z):
        node = self.compute("ShaderNodeCombineXYZ", {"X": x, "Y": y, "Z": z})
        return socket(node.outputs, "Vector")

    def separate(self, vector):
        node = self.compute("ShaderNodeSeparateXYZ", {"Vector": vector})
        return tuple(socket(node.outputs, axis) for axis in "XYZ")

    def clamp(self, value, low, high):
        node = self.compute("ShaderNodeClamp", {"Value": value, "Min": low, "Max": high})
        return socket(node.outputs, "Result")

    def mix(self, a, b, factor):
        """Vector a + factor (b - a)."""
        node = self.compute("ShaderNodeMix", {"Factor_Float": factor, "A_Vector": a, "B_Vector": b},
                            data_type="VECTOR", clamp_factor=False)
        return socket(node.outputs, "Result_Vector")

    def texel(self, image, uv):
        """Colour of ``image``'s texel under ``uv``, unfiltered (closest texel, edges extended)."""
        node = self.compute("ShaderNodeTexImage", {"Vector": uv}, image=image, interpolation="Closest",
                            extension="EXTEND")
        node.texture_mapping.translation = (0.0, 0.0, 0.0)  # marks the mapping an identity (see above)
        return socket(node.outputs, "Color")

    def group(self, tree, **inputs):
        """A group node of ``tree`` with its inputs fed by name (None leaves one unlinked); returns its
        outputs. Group sockets have generated identifiers, and the interface names them uniquely."""
        node = self.node("ShaderNodeGroup", node_tree=tree)
        for name, value in inputs.items():
            if value is not None:
                self.feed(node.inputs[name], value)
        return node.outputs

    def after(self, barrier, vector):
        """``vector`` unchanged, but computed only once the vector socket ``barrier`` is (barrier * 0 + vector,
        which Cycles does not fold away). Orders evaluation so few values are alive at once."""
        return self.vector("MULTIPLY_ADD", barrier, (0.0, 0.0, 0.0), vector)

    def weighted_sum(self, terms):
        """sum of weight * vector over (weight, vector) pairs; weights are sockets or floats."""
        total = None
        for weight, vector in terms:
            scaled = self.vector("SCALE", vector, scale=weight)
            total = scaled if total is None else self.vector("ADD", total, scaled)
        return total
