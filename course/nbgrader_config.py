"""nbgrader's configuration for this course folder, which nbgrader reads when run here (course/README.md,
"Grading with nbgrader").  One change to nbgrader 0.9.6's autograde, and nothing else.

nbgrader saves each check cell's checksum before it clears the hidden tests from the release, so every untouched
check cell of every student's notebook (a blank release too) differs from its saved checksum, and autograde warns
"Attribute 'checksum' for cell ... has changed" for each (jupyter/nbgrader#1961, open).  Here the warning is kept
for a cell the student changed, and dropped for one that is exactly the release's: the saved source with its
hidden tests cleared as nbgrader's own ClearHiddenTests clears them.  Either way nbgrader puts the saved source
back and grades it, as before.
"""

import copy

from nbgrader.api import MissingEntry
from nbgrader.preprocessors import (CheckCellMetadata, ClearHiddenTests, ClearOutput, DeduplicateIds,
                                    OverwriteCells, OverwriteKernelspec)


class OverwriteCellsAsReleased(OverwriteCells):
    """OverwriteCells, silent about the checksum of a check cell that is as the release has it."""

    def preprocess_cell(self, cell, resources, cell_index):
        self.as_released = self.is_as_released(cell)
        return super().preprocess_cell(cell, resources, cell_index)

    def is_as_released(self, cell):
        grade_id = cell.metadata.get("nbgrader", {}).get("grade_id")
        try:
            saved = self.gradebook.find_source_cell(grade_id, self.notebook_id, self.assignment_id)
        except MissingEntry:
            return False
        released = copy.deepcopy(cell)
        released.source = saved.source
        ClearHiddenTests()._remove_hidden_test_region(released)  # the region nbgrader's release removed
        return released.source == cell.source

    def report_change(self, name, attr, old, new):
        if not (attr == "checksum" and self.as_released):
            super().report_change(name, attr, old, new)


c = get_config()  # noqa: F821  (defined by traitlets, which runs this file)
c.Autograde.sanitize_preprocessors = [ClearOutput, DeduplicateIds, OverwriteKernelspec, OverwriteCellsAsReleased,
                                      CheckCellMetadata]  # nbgrader 0.9.6's list, OverwriteCells replaced
