"""What differs between the Blender versions the add-on supports (4.5 LTS and 5.0)."""


def node_tree(datablock):
    """The node tree of a world or material, created where needed: Blender 5.0 always gives a new one
    a tree, 4.5 only once ``use_nodes`` is set (5.0 deprecates that property, so it is not touched there)."""
    if datablock.node_tree is None:
        datablock.use_nodes = True
    return datablock.node_tree
