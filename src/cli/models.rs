//! `pdcmatch models`: the shipped models, or one model's card.

use pdcmatch::learned::registry::{AUTO, DEFAULT_MODEL, MODELS, find};

#[derive(clap::Args, Debug)]
pub struct ModelsArgs {
    /// Print this model's card (Markdown) instead of the list.
    name: Option<String>,
    /// Print the list as JSON (the same entries as the service's `GET /v1/models`).
    #[arg(long, conflicts_with = "name")]
    json: bool,
}

pub fn run(args: &ModelsArgs) -> anyhow::Result<()> {
    if let Some(name) = &args.name {
        print!("{}", find(name)?.card);
        return Ok(());
    }
    if args.json {
        let list = pdcmatch::server::models::model_list();
        println!("{}", serde_json::to_string_pretty(&list)?);
        return Ok(());
    }
    for m in MODELS {
        let default = if m.name == DEFAULT_MODEL {
            " (default)"
        } else {
            ""
        };
        println!("{}{default}", m.id());
        println!(
            "  input {:?}, categories: {}, trained on {}",
            m.input,
            m.categories.join(", "),
            m.trained_on.join(", ")
        );
        println!("  {}", m.summary);
    }
    println!(
        "{AUTO}\n  runs each model and keeps the map with the higher pair quality \
         (`--model {AUTO}`)\n\n`pdcmatch models NAME` prints a model's card; `--model NAME` picks \
         one for match, eval and the service's `\"model\"` option."
    );
    Ok(())
}
