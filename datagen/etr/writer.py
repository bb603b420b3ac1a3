"""A treebank written as ETR's XML files (the generator's output; the reader then parses it)."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Iterable

from datagen.etr.treebank import Command, Layout, Scene


def xml_bytes(root: ET.Element) -> bytes:
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="utf-8", xml_declaration=True) + b"\n"


def treebank_xml(
    layouts: Iterable[Layout], scenes: Iterable[Scene], commands: Iterable[Command], comments: dict[int, str]
) -> dict[str, bytes]:
    """The four XML files of a treebank, by file name."""
    root = ET.Element("layouts")
    for lay in layouts:
        el = ET.SubElement(root, "layout", id=str(lay.id))
        shapes = ET.SubElement(el, "shapes")
        for b in lay.blocks:
            ET.SubElement(shapes, b.shape, color=b.color, position=f"{b.x} {b.y} {b.z}")
    files = {"layouts.xml": xml_bytes(root)}

    root = ET.Element("scenes")
    for s in scenes:
        el = ET.SubElement(root, "scene", id=str(s.id))
        ET.SubElement(el, "before", layoutId=str(s.before))
        ET.SubElement(el, "after", layoutId=str(s.after))
    files["scenes.xml"] = xml_bytes(root)

    root = ET.Element("commands")
    for c in commands:
        ET.SubElement(root, "command", id=str(c.id), sceneId=str(c.scene_id), text=c.text)
    files["commands.xml"] = xml_bytes(root)

    root = ET.Element("comments")
    for cid, comment in sorted(comments.items()):
        ET.SubElement(root, "command", id=str(cid), comment=comment)
    files["comments.xml"] = xml_bytes(root)
    return files
