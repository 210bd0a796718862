"""The options of `harmonicff acquire` that plan a sequential campaign, as one option group.

`acquire` without `--budget` plays one batch, the recipe's excitation; with it, a campaign that
`pipeline.campaign.campaign_plan` checks and sizes. The group keeps that planning out of the command:
it says which of its options were given and turns them into the campaign (or refuses them without a
budget).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Annotated

import typer

from .cli_options import duration_s
from .errors import UserError
from .recipes import plant_params

if TYPE_CHECKING:
    from .schemas import Campaign, Recipe

BudgetOpt = Annotated[
    str | None,
    typer.Option(help="run a sequential campaign within this rig time, e.g. 1h, 15min (default: one batch)"),
]
RoundsOpt = Annotated[int | None, typer.Option(help="campaign: most rounds, the space-filling start included")]
PriorParamOpt = Annotated[
    list[str] | None,
    typer.Option(help="campaign: the rough model for the prior is the plant with NAME=VALUE (repeatable)"),
]
PriorSamplesOpt = Annotated[int, typer.Option(help="campaign: signals simulated on the prior model (0: no prior)")]
PriorEpochsOpt = Annotated[
    int | None,
    typer.Option(help="campaign: epochs of the prior's pre-training (default: recipe's [campaign], else 200)", min=1),
]
RoughPriorSamplesOpt = Annotated[
    int | None,
    typer.Option(
        help="campaign, with --calibrate-prior: signals of the rough prior, which proposes round 0 only "
        "(default: --prior-samples)",
        min=1,
    ),
]
RoughPriorEpochsOpt = Annotated[
    int | None,
    typer.Option(help="campaign, with --calibrate-prior: epochs of the rough prior (default: --prior-epochs)", min=1),
]
PolishProposalsOpt = Annotated[
    bool, typer.Option(help="campaign: centre proposals on G's input polished through F (what validate plays)")
]
ReferencePoolOpt = Annotated[
    int, typer.Option(help="campaign: class references drawn per signal, the uncertain ones played", min=1)
]
StartFractionOpt = Annotated[
    float | None,
    typer.Option(help="campaign: share of the budget for the space-filling start (default: the recipe's)"),
]
CalibratePriorOpt = Annotated[
    bool, typer.Option(help="campaign: fit the --prior-param values to round 0's recordings, pre-train the prior again")
]
FineTuneLrOpt = Annotated[
    float | None,
    typer.Option(help="campaign: learning rate of the final surrogate's fine-tune from the prior (default: recipe's)"),
]
FineTuneEpochsOpt = Annotated[
    int | None,
    typer.Option(help="campaign: epochs of that fine-tune (0: the prior kept as it is; default: recipe's)", min=0),
]

# the Campaign settings an option sets only when given: None leaves them to the recipe's [campaign] table
OPTIONAL = (
    "start_fraction",
    "prior_epochs",
    "fine_tune_lr",
    "fine_tune_epochs",
    "rough_prior_samples",
    "rough_prior_epochs",
)


@dataclass(frozen=True)
class CampaignSettings:
    """`--budget` and the options that plan the campaign it runs (each field's option says what it does)."""

    budget: BudgetOpt = None
    rounds: RoundsOpt = None
    prior_param: PriorParamOpt = None
    prior_samples: PriorSamplesOpt = 0
    prior_epochs: PriorEpochsOpt = None
    rough_prior_samples: RoughPriorSamplesOpt = None
    rough_prior_epochs: RoughPriorEpochsOpt = None
    polish_proposals: PolishProposalsOpt = False
    reference_pool: ReferencePoolOpt = 1
    start_fraction: StartFractionOpt = None
    calibrate_prior: CalibratePriorOpt = False
    fine_tune_lr: FineTuneLrOpt = None
    fine_tune_epochs: FineTuneEpochsOpt = None

    def given(self) -> list[str]:
        """The planning options set to other than their defaults (`--budget` aside), as typed; a value is
        given even where it is falsy (`--fine-tune-epochs 0`)."""
        return [
            f"--{f.name.replace('_', '-')}"
            for f in fields(self)
            if f.name != "budget" and getattr(self, f.name) not in (f.default, None, [])
        ]

    def plan(self, recipe: Recipe) -> Campaign | None:
        """The campaign these options plan on `recipe` (`campaign_plan`), or None without `--budget`: one
        batch, which takes none of the other options (UserError if any was given)."""
        if self.budget is None:
            if self.given():
                raise UserError(
                    "--rounds, --start-fraction, --prior-param, --prior-samples, --prior-epochs, --calibrate-prior, "
                    "--rough-prior-samples, --rough-prior-epochs, --fine-tune-lr, --fine-tune-epochs, "
                    "--polish-proposals and --reference-pool plan a campaign: give --budget too"
                )
            return None
        from .pipeline.campaign import campaign_plan

        optional = {name: getattr(self, name) for name in OPTIONAL if getattr(self, name) is not None}
        return campaign_plan(
            duration_s(self.budget),
            self.rounds,
            plant_params(self.prior_param, "--prior-param"),
            self.prior_samples,
            recipe=recipe,
            polish_proposals=self.polish_proposals,
            reference_pool=self.reference_pool,
            calibrate_prior=self.calibrate_prior,
            **optional,
        )
