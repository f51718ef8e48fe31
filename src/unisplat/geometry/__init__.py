"""Pure torch geometry under the project's single camera convention (see ``camera``)."""
