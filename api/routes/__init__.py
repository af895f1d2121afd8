"""One ``APIRouter`` per resource: health, datasets, designs, stages."""
